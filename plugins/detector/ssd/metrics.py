"""Average precision at IoU 0.5 (AP50), VOC style with all-point interpolation.

Detections of every frame are ranked together by score. Going down the ranking, a
detection is a true positive when its best-overlapping ground-truth box of its own frame
has IoU >= the threshold and was not already taken by a higher-scored detection;
otherwise it is a false positive (a miss or a duplicate). AP is the area under the
precision-recall curve after precision has been made monotonically non-increasing (each
point takes the best precision at any higher recall) -- the PASCAL VOC 2010+ definition.

Optional `ignored` boxes play VOC's 'difficult' objects (slivers of an object peeking out
from under a pile): a detection whose best match is one of them counts neither as a hit
nor as a false positive, and they are not part of the recall.
"""

from __future__ import annotations

from collections.abc import Sequence

Box = Sequence[float]  # x, y, w, h in pixels


def _iou(a: Box, b: Box) -> float:
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


def average_precision(
    detections: Sequence[Sequence[tuple[Box, float]]],
    truths: Sequence[Sequence[Box]],
    iou_threshold: float = 0.5,
    ignored: Sequence[Sequence[Box]] | None = None,
) -> float:
    """AP over frames: `detections[i]` are (box, score) pairs and `truths[i]` the
    ground-truth boxes of frame i, all [x, y, w, h]; `ignored[i]`, when given, the boxes
    of frame i that may be found but need not be. No ground truth at all gives 0.0 when
    something was detected (and not ignored) and 1.0 when nothing was.
    """
    if len(detections) != len(truths):
        raise ValueError(f"average_precision: {len(detections)} frames of detections but "
                         f"{len(truths)} of ground truth")
    if ignored is None:
        ignored = [[] for _ in truths]
    elif len(ignored) != len(truths):
        raise ValueError(f"average_precision: {len(ignored)} frames of ignored boxes but "
                         f"{len(truths)} of ground truth")
    n_truth = sum(len(t) for t in truths)
    ranked = sorted(
        ((score, frame, box) for frame, dets in enumerate(detections) for box, score in dets),
        key=lambda item: -item[0],
    )
    matched = [[False] * len(t) for t in truths]
    hits = []
    for _, frame, box in ranked:
        best, best_iou = -1, -1.0
        for j, truth in enumerate(truths[frame]):
            overlap = _iou(box, truth)
            if overlap > best_iou:
                best, best_iou = j, overlap
        # its best match is an ignored box: out of the count, neither hit nor miss
        ignored_iou = max((_iou(box, b) for b in ignored[frame]), default=0.0)
        if ignored_iou >= iou_threshold and ignored_iou > best_iou:
            continue
        hit = best >= 0 and best_iou >= iou_threshold and not matched[frame][best]
        if hit:
            matched[frame][best] = True
        hits.append(hit)
    if n_truth == 0:
        return 0.0 if hits else 1.0

    recalls, precisions = [0.0], [1.0]
    tp = 0
    for rank, hit in enumerate(hits, start=1):
        tp += hit
        recalls.append(tp / n_truth)
        precisions.append(tp / rank)
    # precision envelope from the right, then sum the rectangles where recall rises
    for i in range(len(precisions) - 2, -1, -1):
        precisions[i] = max(precisions[i], precisions[i + 1])
    ap = 0.0
    for i in range(1, len(recalls)):
        ap += (recalls[i] - recalls[i - 1]) * precisions[i]
    return ap
