"""The Kamino-format scene generator: synthetic off-road frames a small CNN can learn.

Real Kamino cannot ship with the tool, yet every command (train, compress, evaluate) needs frames
with the same layout, file format and hard cases. This package writes scenes that mimic them:

* the Kamino folder tree, LabelMe 3.5.0 files with the JPEG embedded, sequence-style file names
  and a ``manifest.csv`` (condition, dust flag, by-sequence split);
* the dataset's hard case: a dirt track of almost the colour of the surrounding sand, told apart
  only by a slightly different hue, a smoother surface, tyre tracks and banks along its edges;
* objects of all nine classes, drawn as shaded silhouettes whose size follows the distance to
  the horizon, annotated as polygons with instance suffixes (``car-0``, ``dog-0``);
* day / evening / night / rain visibility and dust haze, in fractions recorded in
  ``generator.json``.

Everything derives from one seed (numpy ``Generator`` per sequence and per frame, OpenCV JPEG
encoding), so the same seed writes byte-identical files. Noise textures are made at low
resolution and upscaled, which keeps a 1920×1208 frame well under 0.3 s.

One module per stage, in the order a frame is made: :mod:`.plan` (which sequences, conditions
and splits), :mod:`.world` (a sequence's palette, road and objects) with :mod:`.silhouettes`
(the objects' drawings), :mod:`.render` (one frame: road, ground, sky, on the perspective of
:mod:`.geometry` and the noise of :mod:`.textures`), :mod:`.objects` (projected silhouettes and
their annotations), :mod:`.visibility` (light, dust, sensor noise) and :mod:`.output` (the
folder, manifest and metadata).
"""

from .output import GENERATOR_NAME, GENERATOR_VERSION, generate, read_generator_meta
from .plan import MIN_EVAL_FRAMES, plan_sequences

__all__ = [
    "GENERATOR_NAME",
    "GENERATOR_VERSION",
    "MIN_EVAL_FRAMES",
    "generate",
    "plan_sequences",
    "read_generator_meta",
]
