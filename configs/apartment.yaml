# Apartment (Azure Kinect) and own recordings: K = 10, M = 5000, M_t = 1000, tracking 50 iterations at 3e-3.
tracking: {iters: 50, lr: 3.0e-3, pixels: 1000}
mapping: {every: 5, pixels: 5000, window: 10}
