"""Frame decoding with and without the helper thread (``WORLDDRIVE_PARALLEL_DECODE``)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from service.errors import ApiError
from service.uploads import decode_frames
from tests.service.service_testkit import image_bytes

MAX_PIXELS = 1000 * 1000


@pytest.fixture
def helper():
    pool = ThreadPoolExecutor(max_workers=1)
    yield pool
    pool.shutdown()


def test_the_helper_gives_the_same_frames_in_order(helper):
    blobs = [image_bytes(i, (120 + 8 * i, 200)) for i in range(3)] + [image_bytes(9, (64, 128), "PNG")]
    alone = decode_frames(blobs, "frames", MAX_PIXELS, (64, 128))
    helped = decode_frames(blobs, "frames", MAX_PIXELS, (64, 128), helper)
    assert [image.shape for image in helped] == [image.shape for image in alone]
    for a, b in zip(alone, helped, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    ("bad", "named"), [((1, 3), "frames[1]"), ((3,), "frames[3]"), ((0, 2), "frames[0]")]
)
def test_the_first_bad_frame_is_named_with_or_without_the_helper(helper, bad, named):
    blobs = [image_bytes(i) for i in range(4)]
    for index in bad:
        blobs[index] = b"\xff\xd8\xff not really a jpeg"
    for pool in (None, helper):
        with pytest.raises(ApiError) as caught:
            decode_frames(blobs, "frames", MAX_PIXELS, None, pool)
        assert caught.value.field == named


def test_a_helper_that_was_shut_down_decodes_on_the_caller():
    pool = ThreadPoolExecutor(max_workers=1)
    pool.shutdown()
    blobs = [image_bytes(i) for i in range(4)]
    images = decode_frames(blobs, "frames", MAX_PIXELS, None, pool)
    assert len(images) == 4 and all(image.shape == (90, 160, 3) for image in images)
