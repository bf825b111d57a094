# Paper stage 1a: pre-train on Scene Flow from scratch with ReLU (scripts/sceneflow.sh: 20 epochs,
# lrepochs "12,16,18,20:2", maxdisp 256, the reference's 256x512 crops). Needs the dataset on disk:
# set train.root / val.root (python -m model.train --config ... train.root=/data/sceneflow).
name: sceneflow_relu
seed: 1
device: cuda
precision: bf16
num_threads: 8
num_workers: 8
max_disparity: 256
activation: relu
batch_size: 8                # the paper's batch (8 on 2 V100); the shipped scripts use 1
lr: 0.001
lr_schedule: "12,16,18,20:2"
schedule_unit: epoch
epochs: 20
train: {type: sceneflow, root: /data/sceneflow, split: TRAIN}
augment: {chromatic: true, crop: [256, 512], occlusion_prob: 0.5}
val: {type: sceneflow, root: /data/sceneflow, split: TEST}
val_every: 5000
val_max_pairs: 50
checkpoint_minutes: 30
