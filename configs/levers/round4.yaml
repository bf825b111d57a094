# Round four's levers (issue 23), each measured on its own: configs/r4_control.yaml plus the
# overrides below (key=value, as on the train command line), the same steps, weights and stream.
# bench/levers.py runs them one after another (resumable) and scores each on configs/suites/heldout.yaml.
# The rule that picks the winners was fixed before the runs: docs/training.md ("The levers").
base: configs/r4_control.yaml
suite: configs/suites/heldout.yaml
levers:
  control: []
  # RAFT-Stereo's saturation jitter (0-1.4), one factor per view one time in five, on top of the
  # reference's asymmetric brightness / gamma / contrast
  saturation:
    - augment.saturation=[0.0, 1.4]
  # the right view up to 1 px off its row (sub-pixel), as a rig's rectification leaves it
  vertical_shift:
    - augment.vertical_shift=1.0
  # RAFT-Stereo's spatial jitter: scale 2^U(-0.2, 0.4), x and y stretched 2^U(-0.2, 0.2) more,
  # scenes rendered at 160x320 and cut back to 128x256 (disparities scale with x)
  stretch:
    - train.height=160
    - train.width=320
    - augment.crop=[128, 256]
    - augment.stretch=[-0.2, 0.4]
    - augment.stretch_xy=0.2
  # RAFT-Stereo's eraser: 1-3 occlusion patches instead of one
  eraser:
    - augment.occlusion_max_count=3
  # ITSA's feature invariance under a shortcut perturbation (its scripts' lambda 0.1, eps 0.5)
  itsa:
    - invariance_weight=0.1
    - invariance_eps=0.5
  # data: disparities over the whole range, near things big (the "fill" layout) in half of the scenes
  fill:
    - train.fill_prob=0.5
  # data: foliage and thin structures (a third of the objects)
  foliage:
    - train.foliage_prob=0.33
  # round three's own changes, each taken back out of the control (the control moved away from round
  # two on the camera and thin sets within 150 steps: which of them did it?)
  no_subpixel:
    - subpixel_weight=0.0
  point_render:
    - train.render=point
    - train.jpeg_mode=independent
    - train.blur_asym=0.3
  skimage_photos:
    - train.photo_sources=[skimage]
