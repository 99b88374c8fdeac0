# Co-Fusion: as Replica, keyframe poses not refined in bundle adjustment (lr 0).
tracking: {iters: 10, lr: 1.0e-3, pixels: 200}
mapping: {every: 5, pixels: 1000, window: 5, lr_pose: 0.0}
