"""The frame encoding: the bytes of the JSON foxglove.RawImage, and back."""

from __future__ import annotations

import base64
import json

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from companion.measurements import Frame
from companion.record import schemas


@given(
    st.integers(1, 48),
    st.integers(1, 64),
    st.integers(0, 7),
    st.integers(0, 2**40),
    st.floats(0.0, 1e6, allow_nan=False),
    st.integers(0, 2**32 - 1),
)
def test_that_a_frame_encodes_to_the_json_of_its_raw_image_exactly(
    h: int, w: int, camera: int, seq: int, t_s: float, seed: int
) -> None:
    image = np.random.default_rng(seed).integers(0, 256, (h, w), dtype=np.uint8)
    frame = Frame(camera, t_s, image, seq)
    sec, nsec = divmod(schemas.t_ns_from_s(t_s), 1_000_000_000)
    whole = {
        "timestamp": {"sec": sec, "nsec": nsec},
        "frame_id": f"camera{camera}",
        "width": w,
        "height": h,
        "encoding": "mono8",
        "step": w,
        "data": base64.b64encode(image.tobytes()).decode("ascii"),
        "camera_id": camera,
        "seq": seq,
    }
    data = schemas.encode_frame(frame)
    assert data == json.dumps(whole, separators=(",", ":")).encode()
    back = schemas.decode(schemas.camera_channel(camera).schema_name, data)
    assert isinstance(back, Frame)
    assert back.camera_id == camera and back.seq == seq and np.array_equal(back.image, image)
