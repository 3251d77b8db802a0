# A busier scene: piles, look-alikes and meshes, closer to the paper's images.
format: 1
name: cluttered
seed: 23
objects:
  - {id: can_red, shape: cylinder, size: [0.033, 0.12], color: red, box: tl, at: [-0.25, 0.2]}
  - {id: can_gray, shape: cylinder, size: [0.03, 0.1], color: gray, box: tl, at: [0.2, 0.25]}
  - {id: book_purple, shape: box, size: [0.15, 0.2, 0.03], color: purple, box: tl, at: [0.0, -0.15], yaw: 10}
  - {id: tissue, shape: box, size: [0.12, 0.22, 0.08], color: [white, blue], box: tl, at: [0.05, -0.1], yaw: 80}
  - {id: duck, shape: "mesh:duck", scale: 1.3, box: tr, at: [-0.2, 0.1]}
  - {id: ball_orange, shape: sphere, size: [0.04], color: orange, box: tr, at: [0.2, -0.2]}
  - {id: block_green, shape: box, size: [0.07, 0.07, 0.07], color: green, box: tr, at: [0.25, 0.25]}
  - {id: carton_brown, shape: box, size: [0.14, 0.1, 0.05], color: brown, box: bl, at: [-0.1, 0.0], yaw: 30}
  - {id: carton_black, shape: box, size: [0.13, 0.1, 0.05], color: black, box: bl, at: [-0.05, 0.05], yaw: 60}
  - {id: bottle, shape: cylinder, size: [0.035, 0.2], color: blue, box: bl, at: [0.3, -0.3], pose: lying, yaw: 45}
  - {id: thing, shape: "unknown:013", scale: 0.9, color: pink, box: br, at: [0.0, 0.2]}
  - {id: sponge, shape: box, size: [0.1, 0.07, 0.04], color: green, box: br, at: [-0.25, -0.2], material: porous}
  - {id: box_white, shape: box, size: [0.16, 0.11, 0.03], color: white, box: br, at: [0.2, -0.15]}
instructions:
  - text: "pick up the purple book and put it in the bottom right box"
    target: book_purple
    destination: br
  - text: "grab the orange ball from the top right and move it to the top left bin"
    target: ball_orange
    destination: tl
  - text: "the black carton goes into the upper right box please"
    target: carton_black
    destination: tr
