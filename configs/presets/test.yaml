# Tiny settings for the test suite: a 40-frame 160x120 synthetic sequence in about 40 s on 2 cores.
# Fewer samples per ray (16 + 8) and pixels than the paper; LM tracking (see cpu.yaml); the
# mid-grid rate suits nicepipe's pretrained decoders (0.1, the paper's, overshoots with them:
# 1.7 vs 3.8 cm mean depth error after the first mapping call on a synthetic room).
all:
  checkpoint_every: 20
  sampling: {n_stratified: 16, n_importance: 8}
  tracking: {optimizer: lm, iters: 15, pixels: 200, ignore_edge: 4}
  mapping: {every: 2, iters: 15, first_iters: 100, pixels: 500, window: 4, keyframe_every: 4, lr_middle: 0.02}
