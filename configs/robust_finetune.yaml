# Paper stage 2 (scripts/robust.sh): joint fine-tuning on KITTI 2012 + 2015, ETH3D (repeated twice,
# as the reference's ConcatDataset does) and Middlebury at half resolution; 400 epochs, lr 1e-3
# divided by 10 after epoch 300, occlusion probability 0.2, 256x512 crops.
name: robust_finetune
seed: 1
device: cuda
precision: bf16
num_threads: 8
num_workers: 8
max_disparity: 256
activation: mish
init_from: runs/sceneflow_mish   # a checkpoint file, or a run folder (its latest checkpoint)
batch_size: 8
lr: 0.001
lr_schedule: "300:10"
schedule_unit: epoch
epochs: 400
train:
  type: concat
  parts:
    - {type: kitti, root: /data/kitti2012, year: 2012}
    - {type: kitti, root: /data/kitti2015, year: 2015}
    - {type: eth3d, root: /data/eth3d, repeat: 2}
    - {type: middlebury, root: /data/middlebury2014, half_resolution: true}
augment: {chromatic: true, crop: [256, 512], occlusion_prob: 0.2}
val: {type: kitti, root: /data/kitti2015, year: 2015}
val_every: 2000
val_max_pairs: 20
checkpoint_minutes: 30
