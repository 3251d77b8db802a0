# A sponge (porous: the cup never seals) beside a rigid carton of the same colour family.
format: 1
name: porous-sponge
seed: 5
objects:
  - id: sponge
    shape: box
    size: [0.11, 0.07, 0.04]
    color: yellow
    box: tl
    at: [0.0, 0.0]
    material: porous
  - id: carton
    shape: box
    size: [0.12, 0.08, 0.05]
    color: blue
    box: tr
    at: [0.0, 0.0]
instructions:
  - text: "put the yellow sponge in the bottom left box"
    target: sponge
    destination: bl
  - text: "put the blue carton in the bottom right box"
    target: carton
    destination: br
