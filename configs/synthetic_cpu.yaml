# The shipped checkpoint: CFNet (full network, reference layout) trained from scratch on procedural
# synthetic scenes on a 2-core CPU, one intra-op thread and one data worker (the other core stays free).
# Why these numbers: docs/training.md. Resume with --resume auto; stop any time (SIGTERM checkpoints).
name: synthetic_cpu
seed: 1
device: cpu
precision: fp32
num_threads: 1
num_workers: 1
prefetch_factor: 4

max_disparity: 96            # multiple of 32; scenes stay below 90 px
activation: relu             # paper's switch training: ReLU first ...
switch_to_mish_at: 600       # ... then Mish from this step on (same weights, fresh Adam)
batch_size: 2
lr: 0.001
lr_schedule: "6000,9000,11000:2"   # the reference's halving rule, in steps
schedule_unit: step
max_steps: 12000             # an upper bound: the run is stopped and resumed across sessions

train:
  type: synthetic
  length: 1000000            # scene i is a pure function of (seed, i): effectively never repeats
  seed: 0
  height: 96
  width: 192
  max_disparity: 90
augment:
  chromatic: true            # asymmetric, on top of the generator's own per-camera photometry
  crop: null                 # scenes are rendered at the training size
  occlusion_prob: 0.5        # SceneFlow's value (the synthetic set plays the pre-training role)
  occlusion_row_half: [13, 38]   # the reference's [35, 100) x [25, 75) scaled by 96/256 and 192/512
  occlusion_col_half: [9, 28]
val:
  type: synthetic
  length: 4
  seed: 1000                 # held out: a seed the training stream never uses
  height: 96
  width: 192
  max_disparity: 90
  photometric: true
val_every: 100
val_max_pairs: 4
log_every: 10
checkpoint_minutes: 15
keep_checkpoints: 2
