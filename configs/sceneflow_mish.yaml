# Paper stage 1b: switch to Mish and prolong pre-training 15 epochs, starting from the ReLU weights
# (same state_dict layout; fresh Adam as a second reference run with --loadckpt would). The paper
# gives no schedule for this phase; we halve at 10 and 13.
name: sceneflow_mish
seed: 1
device: cuda
precision: bf16
num_threads: 8
num_workers: 8
max_disparity: 256
activation: mish
init_from: runs/sceneflow_relu   # a checkpoint file, or a run folder (its latest checkpoint)
batch_size: 8
lr: 0.001
lr_schedule: "10,13:2"
schedule_unit: epoch
epochs: 15
train: {type: sceneflow, root: /data/sceneflow, split: TRAIN}
augment: {chromatic: true, crop: [256, 512], occlusion_prob: 0.5}
val: {type: sceneflow, root: /data/sceneflow, split: TEST}
val_every: 5000
val_max_pairs: 50
checkpoint_minutes: 30
