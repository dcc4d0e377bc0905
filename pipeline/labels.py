"""The label codes every layer shares, numpy-free (a leaf: manifests validate against them without numpy).

- body parts (`Part`, the unclothed and leg sets): the body layer labels vertices and body points with them;
- the 0/1/2 label set: cut-map labels of body points (unclothed / deformed / generated) and, with the same codes,
  the demo source's ground-truth scan labels (skin / near-body garment / loose garment);
- `NO_LABEL` (255): the one sentinel of "no label here": UV pixels without a body point, scan points and body points
  of a real capture (ReSynth), which carries no ground truth.
"""

from __future__ import annotations

from enum import IntEnum


class Part(IntEnum):
    TORSO = 0
    HEAD = 1
    HAND_L = 2
    HAND_R = 3
    FOOT_L = 4
    FOOT_R = 5
    UPPERLEG_L = 6
    UPPERLEG_R = 7
    LOWERLEG_L = 8
    LOWERLEG_R = 9
    ARM_L = 10
    ARM_R = 11


UNCLOTHED_PARTS: frozenset[Part] = frozenset({Part.HEAD, Part.HAND_L, Part.HAND_R, Part.FOOT_L, Part.FOOT_R})
# The generator's condition parts, in the order of its part encoder.
LEG_PARTS: tuple[Part, ...] = (Part.UPPERLEG_L, Part.UPPERLEG_R, Part.LOWERLEG_L, Part.LOWERLEG_R)

UNCLOTHED, DEFORMED, GENERATED = 0, 1, 2
LABEL_NAMES = ("unclothed", "deformed", "generated")
LABEL_RGB = ((240, 200, 40), (60, 110, 220), (70, 180, 80))  # the cut-map colours, paper: yellow / blue / green
# The demo's ground-truth scan labels are the cut-map labels of what each scan point covers.
LABEL_SKIN, LABEL_NEAR, LABEL_LOOSE = UNCLOTHED, DEFORMED, GENERATED
NO_LABEL = 255
