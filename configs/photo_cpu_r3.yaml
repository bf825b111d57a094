# Round three of the shipped checkpoint's training (issue 20): CFNet, reference layout, on a 2-core
# CPU, resumed from round two's weights on scenes rendered alike in both views (area rendering,
# paired JPEG, a milder blur asymmetry) with 55 photographs instead of 18. Why these numbers:
# docs/training.md ("Round three"). Resume with --resume auto; SIGTERM finishes the step and checkpoints.
name: photo_cpu_r3
seed: 3
device: cpu
precision: fp32              # bf16 only where native (AMX / AVX-512-BF16); the AMD EPYC of this run has AVX2 only
num_threads: 2
num_workers: 1
prefetch_factor: 4

init_from: weights/cfnet_synthetic.fp16.pt   # round two (ee5e8f628fc3); ignored when resuming
max_disparity: 96
activation: relu
switch_to_mish_at: null
batch_size: 2
lr: 0.0005                   # round two ended at 2.5e-4; a fresh Adam restarts below the reference's 1e-3
lr_schedule: "1300,1500:2"   # halvings put where this session's run should end (set on resume at step 691, moved at step 930 when the machine went quieter)
schedule_unit: step
max_steps: 20000
# the final stage's distribution against the two-hot target of the ground truth (docs/training.md,
# "The sub-pixel distribution loss"): 0.7 gives ~30 % of the final stage's gradient norm
subpixel_weight: 0.7
subpixel_stages: [s2]

train:
  type: synthetic
  length: 1000000
  seed: 3                    # a stream round two never drew (it used seed 0)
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
  blur_asym: 0.1             # the motorcycle pair's own sharpness ratio is closer to 0.1's than 0.3's
  jpeg_prob: 0.3
  jpeg_mode: paired          # a robot's encoder compresses both cameras alike
  render: area               # both views integrate the scene over each pixel alike
  supersample: 4
augment:
  chromatic: true
  crop: null
  occlusion_prob: 0.5
  occlusion_row_half: [17, 50]
  occlusion_col_half: [12, 38]
val:                         # round two's held-out distribution (seed 1000), so the numbers compare
  type: synthetic
  length: 8
  seed: 1000
  height: 128
  width: 256
  max_disparity: 90
  min_objects: 2
  max_objects: 10
  photo_prob: 0.8
  curved_prob: 0.35
  view_light: 0.15
  blur_prob: 0.4
  blur_asym: 0.3
  jpeg_prob: 0.3
val_every: 250
val_max_pairs: 8
monitor:
  type: motorcycle           # logged only: never trained on, never used to pick a checkpoint
monitor_every: 500
log_every: 10
checkpoint_minutes: 5
keep_checkpoints: 2
