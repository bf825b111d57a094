# Round four's long run (issue 23): the control recipe (configs/r4_control.yaml) continued from the
# control lever's step-150 checkpoint (same stream, same Adam state), validated on the held-out
# suite's first 8 pairs per set every 300 steps, a checkpoint kept at each validation so the suite
# can pick one at the end. Changes made on resume (levers that helped, LR milestones, threads) are
# listed in docs/training.md ("Round four: the long run") with the step they took effect.
#   mkdir -p runs/r4_long && OMP_WAIT_POLICY=PASSIVE setsid nohup .venv/bin/python -m model.train \
#     --config configs/r4_long.yaml --resume runs/levers/control/checkpoint_000150.ckpt >> runs/r4_long/log.txt 2>&1 &
#   (afterwards --resume auto; the step-600 checkpoint is round four's shipped file, 8cf740b52c0c)
name: r4_long
seed: 4
device: cpu
precision: fp32              # bf16 only where native (AMX / AVX-512-BF16); the AMD EPYC has AVX2 only
num_threads: 1               # shares the cores with the lever runs; 2 once they are done
num_workers: 1
prefetch_factor: 4

init_from: runs/w/r2.fp16.pt
max_disparity: 96
activation: relu
switch_to_mish_at: null
batch_size: 2
lr: 0.0000625                # 2.5e-4 (round two's last LR, the control's) to step 532, then a quarter of it
lr_schedule: ""
schedule_unit: step
max_steps: 20000
subpixel_weight: 0.7
subpixel_stages: [s2]

train:
  type: synthetic
  length: 1000000
  seed: 4                    # a stream neither round two (0) nor round three (3) drew
  height: 128
  width: 256
  max_disparity: 90
  min_objects: 2
  max_objects: 10
  photo_prob: 0.8
  photo_sources: [skimage, lomiri, mate, plasma]
  curved_prob: 0.35
  view_light: 0.15
  blur_prob: 0.4
  blur_asym: 0.3              # the point_render lever (the one that helped) from step 274; before: 0.1
  jpeg_prob: 0.3
  jpeg_mode: independent      # point_render, from step 274; before: paired
  render: point               # point_render, from step 274; before: area
  supersample: 4
augment:
  chromatic: true
  crop: null
  occlusion_prob: 0.5
  occlusion_row_half: [17, 50]
  occlusion_col_half: [12, 38]
val:                         # the suite's first 8 pairs of each set (256x512): the judge, never trained on
  type: suite
  path: configs/suites/heldout.yaml
  pairs: 8
val_every: 300
val_max_pairs: 24
monitor: null                # the motorcycle pair is scored at the end only, for the report
log_every: 10
checkpoint_minutes: 20
checkpoint_every: 300
keep_checkpoints: 60
