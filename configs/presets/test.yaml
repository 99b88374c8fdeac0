# Tiny settings for the test suite: a 40-frame 160x120 synthetic sequence in well under a minute.
all:
  checkpoint_every: 20
  tracking: {iters: 10, pixels: 200, ignore_edge: 4, lr: 2.0e-3}
  mapping: {every: 5, iters: 20, first_iters: 150, pixels: 600, window: 4, keyframe_every: 5}
