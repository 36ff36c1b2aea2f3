"""Raw ``sensor_msgs/Image`` payloads -> pictures (rows ``step`` bytes apart, padding allowed)."""

from __future__ import annotations

import numpy as np

from pipeline.video.pictures import Decoded, Failure

RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}


def decode_raw(index: int, stamp_ns: int, msg) -> Decoded | Failure:
    """A sensor_msgs/Image (rgb8, bgr8, mono8; ``step`` bytes per row) -> Decoded view, or a Failure."""
    encoding = str(msg.encoding).lower()
    channels = RAW_CHANNELS.get(encoding)
    if channels is None:
        return Failure(index, stamp_ns, "wrong_schema",
                       f"raw image encoding {msg.encoding!r} is not supported (supported: {sorted(RAW_CHANNELS)})")
    w, h, step = int(msg.width), int(msg.height), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    row = w * channels
    if w <= 0 or h <= 0 or step < row or data.size < step * (h - 1) + row:
        return Failure(index, stamp_ns, "corrupt_frame", f"frame {index}: {encoding} {w}x{h} step {step} needs "
                       f"{step * (h - 1) + row} bytes, message has {data.size}")
    if data.size < step * h:  # last row's padding omitted
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = data[:step * h].reshape(h, step)[:, :row]
    layout = {"rgb8": "rgb", "bgr8": "bgr", "mono8": "gray"}[encoding]
    image = rows if channels == 1 else rows.reshape(h, w, channels)
    return Decoded(index, stamp_ns, layout, (w, h), (image,))
