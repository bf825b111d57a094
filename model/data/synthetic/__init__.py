"""Procedural stereo scenes with exact ground-truth disparity (numpy only, fast enough to feed training).

A scene is a stack of planar layers seen by a rectified stereo pair:

* a **background plane** covering the whole view, slanted (often like a ground plane: disparity
  growing towards the bottom);
* several **foreground objects** (ellipses, convex polygons, star-shaped blobs, thin poles), each a
  slanted plane at its own depth, occluding what lies behind.

Each layer carries a texture painted in left-image coordinates: 1/f^a noise (natural images have
roughly a 1/f amplitude spectrum), sometimes thresholded into blotches, or (``photo_prob``) a crop of
a natural photograph (:mod:`model.data.photos`, FlyingThings style); some layers are nearly
textureless, some repetitive (stripes, checkers), to include the hard cases of stereo matching.

The package's modules, in the order a scene is made:

* :mod:`~model.data.synthetic.config`: :class:`SyntheticConfig`, the distribution;
* :mod:`~model.data.synthetic.geometry`: outlines and layers, planes or gently curved surfaces whose
  warp into the right view is inverted in closed form (no holes, no splatting);
* :mod:`~model.data.synthetic.textures`: the layers' textures;
* :mod:`~model.data.synthetic.render`: both views, z-buffered on disparity (exact occlusions, exact
  left disparity at every pixel), by the "point" renderer or the "area" one (both views integrate one
  band-limited scene over each pixel, so the right view's sharpness does not depend on the
  disparity's fraction);
* :mod:`~model.data.synthetic.photometry`: per-camera gain, gamma, noise, illumination, blur and
  JPEG, applied last and optional;
* :mod:`~model.data.synthetic.scene`: :func:`generate_scene`, which runs them in that order, and
  :class:`SyntheticScene`, the pair it returns with its ground truth and maps. The same
  generator state gives the same scene (geometry, textures, photometry) in both render modes.
"""

from model.data.synthetic.config import JpegMode, Render, SyntheticConfig
from model.data.synthetic.scene import SyntheticScene, generate_scene

__all__ = ["JpegMode", "Render", "SyntheticConfig", "SyntheticScene", "generate_scene"]
