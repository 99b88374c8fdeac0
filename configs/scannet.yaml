# ScanNet: K = 10, M = 5000, M_t = 1000, tracking 50 iterations at 5e-4.
tracking: {iters: 50, lr: 5.0e-4, pixels: 1000}
mapping: {every: 5, pixels: 5000, window: 10}
