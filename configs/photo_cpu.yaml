# The shipped checkpoint's recipe (second round): CFNet, reference layout, trained on a 2-core CPU
# on FlyingThings-style scenes textured with scikit-image's photographs, initialised from the first
# round's weights. Why these numbers: docs/training.md ("The shipped checkpoint's recipe").
# Resume with --resume auto; stop any time (SIGTERM finishes the step and checkpoints).
name: photo_cpu
seed: 2
device: cpu
precision: bf16              # native on AMX / AVX-512-BF16 CPUs; loss curve checked against fp32
num_threads: 2
num_workers: 1
prefetch_factor: 4

init_from: weights/cfnet_synthetic.fp16.pt   # round one (505 steps); ignored when resuming
max_disparity: 96            # multiple of 32; scenes stay below 90 px, motorcycle's GT below ~70
activation: relu             # no Mish switch: see docs/training.md
switch_to_mish_at: null
batch_size: 2
lr: 0.001
lr_schedule: "3150,3400:2"   # step decay (the reference halves); milestones put where the run ends (set on resume at step 2820)
schedule_unit: step
max_steps: 20000             # an upper bound: stopped and resumed across sessions

train:
  type: synthetic
  length: 1000000            # scene i is a pure function of (seed, i): effectively never repeats
  seed: 0
  height: 128
  width: 256
  max_disparity: 90
  min_objects: 2
  max_objects: 10
  photo_prob: 0.8            # photographs on 80 % of surfaces, procedural (incl. textureless, periodic) on the rest
  curved_prob: 0.35
  view_light: 0.15
  blur_prob: 0.4
  blur_asym: 0.3
  jpeg_prob: 0.3
augment:
  chromatic: true            # asymmetric, on top of the generator's own per-camera photometry
  crop: null                 # scenes are rendered at the training size
  occlusion_prob: 0.5        # SceneFlow's value
  occlusion_row_half: [17, 50]   # the reference's [35, 100) x [25, 75) scaled by 128/256 and 256/512
  occlusion_col_half: [12, 38]
val:
  type: synthetic
  length: 8
  seed: 1000                 # held out: a seed the training stream never uses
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
