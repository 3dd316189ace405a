"""Object masks: --bbox parsing, GrabCut with the human excluded, mask cleaning."""

from __future__ import annotations

import numpy as np
import pytest

from stages.object.fixture import jittered_box, make_object_scene
from stages.object.masks import clean_mask, grabcut_mask, parse_bbox
from stages.object.raster import mask_iou


def test_parse_bbox():
    assert parse_bbox("10, 20,30,40", 100, 100) == (10, 20, 30, 40)
    assert parse_bbox("30,40,10,20", 100, 100) == (10, 20, 30, 40)  # corners in any order
    assert parse_bbox("-5,-5,150,50", 100, 100) == (0, 0, 100, 50)  # clipped
    for bad in ("1,2,3", "a,b,c,d", "1,2,3,nan", "200,200,300,300"):
        with pytest.raises(ValueError):
            parse_bbox(bad, 100, 100)


def test_grabcut_excludes_the_human_and_recovers_the_object():
    sc = make_object_scene(6)
    h, w = sc.mask.shape
    human = np.zeros((h, w), bool)
    ys, xs = np.nonzero(sc.mask)
    human[:, : int(np.median(xs))] = True  # a "human" covering the left half of the object and the image
    image = sc.image.copy()
    image[human] = [0.9, 0.7, 0.6]
    visible = sc.mask & ~human
    m = grabcut_mask(image, jittered_box(sc.mask, 0.1, 3), exclude=human)
    assert not (m & human).any()
    assert mask_iou(m, visible) > 0.8


def test_grabcut_box_on_the_human_is_an_error():
    img = np.random.default_rng(0).random((40, 40, 3)).astype(np.float32)
    with pytest.raises(ValueError, match="human"):
        grabcut_mask(img, (5, 5, 20, 20), exclude=np.ones((40, 40), bool))


def test_clean_mask_keeps_the_largest_component_and_fills_holes():
    m = np.zeros((30, 30), bool)
    m[5:20, 5:20] = True
    m[10:13, 10:13] = False  # a hole
    m[25:27, 25:27] = True  # a speck
    c = clean_mask(m)
    assert c[11, 11] and not c[26, 26] and c.sum() == 15 * 15
