# no callbacks (no checkpoints, plain progress bar)
