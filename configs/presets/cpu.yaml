# A CPU budget per dataset: fewer pixels and iterations than the paper (the default on the CPU).
# The mid-grid rate suits nicepipe's pretrained decoders (see test.yaml).
all:
  tracking: {iters: 10, pixels: 200}
  mapping: {iters: 30, first_iters: 300, pixels: 1000, keyframe_every: 10, lr_middle: 0.02}
tum:
  tracking: {iters: 30, pixels: 1000, lr: 3.0e-3}
  mapping: {every: 2, iters: 30, first_iters: 300, pixels: 1500, window: 6, keyframe_every: 5}
