# Round four's control recipe (issue 23): round three's recipe, started from the checkpoint the
# held-out suite favours (round two, ee5e8f628fc3: configs/suites/heldout.yaml, docs/training.md "Held-out
# sets that predict real pairs"). Every lever of configs/levers/round4.yaml is this file plus its own
# overrides, run for the same steps from the same weights on the same stream (bench/levers.py).
# Round two's weights live in git history: bench/levers.py writes them to runs/w/r2.fp16.pt.
name: r4_control
seed: 4
device: cpu
precision: fp32              # bf16 only where native (AMX / AVX-512-BF16); the AMD EPYC has AVX2 only
num_threads: 2
num_workers: 1
prefetch_factor: 4

init_from: runs/w/r2.fp16.pt
max_disparity: 96
activation: relu
switch_to_mish_at: null
batch_size: 2
lr: 0.00025                  # round two's last LR: short runs that move the weights without a restart's jolt
lr_schedule: ""
schedule_unit: step
max_steps: 150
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
  blur_asym: 0.1
  jpeg_prob: 0.3
  jpeg_mode: paired
  render: area
  supersample: 4
augment:
  chromatic: true
  crop: null
  occlusion_prob: 0.5
  occlusion_row_half: [17, 50]
  occlusion_col_half: [12, 38]
val: null
monitor: null
log_every: 10
checkpoint_minutes: 60
keep_checkpoints: 1
