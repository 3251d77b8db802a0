# The scene `make demo` runs: a few everyday things in the four boxes, three instructions,
# one of which is ambiguous until the operator answers.
format: 1
name: demo
seed: 11
objects:
  - id: red_can
    shape: cylinder
    size: [0.033, 0.12]
    color: red
    box: tl
    at: [-0.2, 0.15]
  - id: blue_book
    shape: box
    size: [0.15, 0.21, 0.03]
    color: blue
    box: tl
    at: [0.18, -0.12]
    yaw: 20
  - id: yellow_ball
    shape: sphere
    size: [0.035]
    color: yellow
    box: tr
    at: [0.1, 0.1]
  - id: green_box_a
    shape: box
    size: [0.12, 0.09, 0.05]
    color: green
    box: bl
    at: [-0.15, 0.1]
  - id: green_box_b
    shape: box
    size: [0.12, 0.09, 0.05]
    color: green
    box: br
    at: [0.15, -0.1]
    yaw: 40
  - id: white_carton
    shape: box
    size: [0.1, 0.16, 0.06]
    color: [white, orange]
    box: br
    at: [-0.2, 0.2]
instructions:
  - text: "put the red can into the bottom right box"
    target: red_can
    destination: br
  - text: "move the green box to the top right bin"
    target: green_box_a
    destination: tr
    answers:
      - "the one in the bottom left box"
  - text: "take the blue book and drop it in the lower left box"
    target: blue_book
    destination: bl
