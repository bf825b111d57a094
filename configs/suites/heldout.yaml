# The held-out suite (issue 23): synthetic sets that decide between checkpoints and recipe levers,
# fixed before any lever was tried. None is ever trained on (their seeds are the suite's own, and
# the camera set's photographs come from the held-out `opencv` source, which no training recipe may
# name). Real pairs with ground truth are never part of it. Why these sets, and how round two and
# round three score on them: docs/training.md ("Held-out sets that predict real pairs").
#
#   python -m model.evaluate.suite --suite configs/suites/heldout.yaml --method r3=weights/cfnet_synthetic.fp16.pt
max_disparity: 96            # the network's search range for every set
sets:
  # A camera no training scene came from: photographs held out from the bank, gamma outside the
  # training range, shot noise, a stronger defocus, a lens's vignetting, a Bayer mosaic
  # demosaiced, JPEG at the same setting on both views; 256x512, twice the training crop.
  camera:
    type: synthetic
    seed: 7100
    length: 24
    height: 256
    width: 512
    max_disparity: 90
    min_objects: 2
    max_objects: 10
    photo_prob: 0.85
    photo_sources: [opencv]
    curved_prob: 0.35
    render: area
    supersample: 4
    gamma_range: [1.3, 1.8]
    noise_range: [0.004, 0.012]
    shot_noise: [0.002, 0.01]
    blur_prob: 0.8
    blur_range: [0.6, 1.3]
    blur_asym: 0.05
    vignetting: 0.4
    bayer_prob: 1.0
    jpeg_prob: 0.5
    jpeg_mode: paired
  # Disparities over the whole range: a ground plane from far to near, near objects big (the
  # "fill" layout), so a third of the pixels lie above 45 px; training's textures and camera.
  fullrange:
    type: synthetic
    seed: 7200
    length: 24
    height: 256
    width: 512
    max_disparity: 90
    fill_prob: 1.0
    min_objects: 2
    max_objects: 8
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
  # Thin structures: foliage (branches, clusters of small leaves) and poles in front of a far
  # background: large, fragmented occlusions; training's textures and camera.
  thin:
    type: synthetic
    seed: 7300
    length: 24
    height: 256
    width: 512
    max_disparity: 90
    min_objects: 4
    max_objects: 10
    foliage_prob: 0.6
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
