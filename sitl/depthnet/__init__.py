"""The small monocular depth network trained on the simulator's imagery (tooling: needs torch)."""
