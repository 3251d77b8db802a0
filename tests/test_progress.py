"""The progress bar: redrawn in place on a terminal, a few whole lines in a log."""

from __future__ import annotations

import io

from orchestrator.progress import ProgressBar


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_file_gets_a_line_at_the_start_and_per_tenth_not_every_redraw() -> None:
    log = io.StringIO()
    bar = ProgressBar(1000, "train", stream=log)
    for done in range(1, 1001):
        bar.update(done, loss=0.25)
    bar.finish()
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue()
    assert len(lines) == 11
    assert lines[0].startswith("train [") and "1/1000 loss 0.250" in lines[0]
    assert "1000/1000" in lines[-1] and "0.0 min left" in lines[-1]


def test_a_terminal_gets_the_line_redrawn_in_place() -> None:
    screen = Terminal()
    bar = ProgressBar(5, "eval", unit="scene", stream=screen)
    for done in range(1, 6):
        bar.update(done)
    bar.finish()
    text = screen.getvalue()
    assert text.count("\r") == 5 and text.endswith("\n") and text.count("\n") == 1
    assert "5/5" in text.rsplit("\r", 1)[1] and "s/scene" in text


def test_a_disabled_bar_prints_nothing() -> None:
    quiet = io.StringIO()
    bar = ProgressBar(3, "x", enabled=False, stream=quiet)
    bar.update(1)
    bar.finish()
    assert quiet.getvalue() == ""
