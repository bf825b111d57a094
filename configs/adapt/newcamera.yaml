# A "new camera" of our own (issue 24, measure step 1): the domain every adaptation setting is
# chosen on, never a real pair. Unlabeled adaptation pairs come from this source (seed 24100, its
# ground truth dropped by the source); the labeled pairs that score the result are the same domain
# at another seed (24200), which adaptation never sees (bench/adapt_newcamera.py).
#
# How it differs from the training scenes (configs/photo_cpu_r3.yaml) and from the held-out
# suite's camera set (configs/suites/heldout.yaml):
#   photographs    opencv-doc's, held out from the texture bank (training: skimage, lomiri, mate, plasma)
#   gamma          0.6-0.8, a brightening curve (training 0.8-1.25, the suite's camera 1.3-1.8)
#   noise          Gaussian 0.015-0.03 and shot noise k 0.004-0.012 (training 0-0.02, no shot noise)
#   blur           90 % of views, sigma 1.0-1.6 px (training 40 %, 0.3-0.8 px)
#   vignetting     0.5 (training none), Bayer mosaic on every view (training none)
#   disparities    2-72 px, the "fill" layout in 60 % of the scenes (training 0.5-90 px, never fill)
#
#   python bench/adapt_newcamera.py            # every variant, then the table (resumable)
name: newcamera
weights: weights/cfnet_synthetic.fp16.pt
source:
  type: synthetic
  seed: 24100
  length: 60
  height: 192
  width: 384
  max_disparity: 72
  min_disparity: 2
  fill_prob: 0.6
  min_objects: 2
  max_objects: 10
  photo_prob: 0.85
  photo_sources: [opencv]
  curved_prob: 0.35
  render: area
  supersample: 4
  gamma_range: [0.6, 0.8]
  noise_range: [0.015, 0.03]
  shot_noise: [0.004, 0.012]
  blur_prob: 0.9
  blur_range: [1.0, 1.6]
  blur_asym: 0.05
  vignetting: 0.5
  bayer_prob: 1.0
  jpeg_prob: 0.6
  jpeg_mode: paired
steps: 80
batch_size: 1
crop: [128, 256]
lr: 5.0e-5
seed: 1
num_threads: 2
num_workers: 1
sgbm_max_disparity: 80
checkpoint_minutes: 5
# the settings chosen here (bench/adapt_newcamera.py's rule: the lowest labeled EPE among the
# variants no worse than the start at bad-1, bad-2 and bad-3; docs/adapt.md §4)
losses:
  photometric: 1.0
  smoothness: 0.05
  outputs: all
  proxy: 0.05
safety:
  heldout_fraction: 0.2
  max_pairs: 8
