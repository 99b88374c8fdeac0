# configs/plans/table2.yaml scaled to a 2-core CPU: synthetic rooms 0-7 of 20 frames at 160x120,
# the test preset, 1 thread per run, 200 depth-L1 views instead of 1000. Make the rooms first, then:
#   for k in 0 1 2 3 4 5 6 7; do
#     nicepipe synth --layout replica --out $WS/raw/replica/synth$k --seed $k --frames 20 --size 160x120
#     nicepipe ingest replica synth$k --src $WS/raw/replica/synth$k
#   done
#   nicepipe batch configs/plans/table2_test.yaml --cpus 2
name: table2-test
preset: test
threads: 1
seeds: 0-2
evaluation: {samples: 200000, depth_views: 200, seed: 0, threshold: 0.05, protocol: [nice-slam, co-slam]}
runs:
  - label: nice
    sequences: [replica/synth0, replica/synth1, replica/synth2, replica/synth3,
                replica/synth4, replica/synth5, replica/synth6, replica/synth7]
    baseline: tsdf
    tsdf_resolution: [256, 512]
  - label: imap
    sequences: [replica/synth0, replica/synth1, replica/synth2, replica/synth3,
                replica/synth4, replica/synth5, replica/synth6, replica/synth7]
    set: [model=imap, imap.render=density]
