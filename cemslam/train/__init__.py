"""Training of the networks: flow / CeMNet / PoseNet and monocular depth."""
