# Paper stage 3 (not scripted by the authors): 50 epochs at lr 1e-4 with Middlebury and ETH3D
# "augmented to the same size as KITTI 2015". We read that as repeating the small sets until each
# has about as many pairs as KITTI 2015's 200 (Middlebury 2014: 23 scenes x 9; ETH3D: 27 x 7), so
# they are not overwhelmed by the large sets. Adjust the repeats to your copies of the datasets.
name: robust_finetune_small
seed: 1
device: cuda
precision: bf16
num_threads: 8
num_workers: 8
max_disparity: 256
activation: mish
init_from: runs/robust_finetune   # a checkpoint file, or a run folder (its latest checkpoint)
batch_size: 8
lr: 0.0001
lr_schedule: ""
schedule_unit: epoch
epochs: 50
train:
  type: concat
  parts:
    - {type: kitti, root: /data/kitti2012, year: 2012}
    - {type: kitti, root: /data/kitti2015, year: 2015}
    - {type: eth3d, root: /data/eth3d, repeat: 7}
    - {type: middlebury, root: /data/middlebury2014, half_resolution: true, repeat: 9}
augment: {chromatic: true, crop: [256, 512], occlusion_prob: 0.2}
val: {type: kitti, root: /data/kitti2015, year: 2015}
val_every: 2000
val_max_pairs: 20
checkpoint_minutes: 30
