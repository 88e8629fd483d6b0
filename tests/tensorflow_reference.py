"""OpenVLA's camera-frame path run by TensorFlow, in a process of its own: TensorFlow's libraries and MuJoCo's EGL
context do not share a process safely (building a LIBERO environment after `import tensorflow` can crash), so the
tests never import TensorFlow themselves.

    python tests/tensorflow_reference.py IN.npz OUT.npz

IN holds `frames` (n, H, W, 3) uint8 and `sizes` (k,); OUT holds, for frame i and size s: `decoded_i` (the JPEG
round trip), `resized_i_s` (the float32 Lanczos-3 output) and `frame_i_s` (OpenVLA's uint8 frame).
"""
import os
import sys

import numpy as np

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # no start-up chatter


def openvla_resize_image(tf, img: np.ndarray, size: int) -> np.ndarray:
    """OpenVLA experiments/robot/libero/libero_utils.py resize_image, verbatim, in TensorFlow."""
    img = tf.image.encode_jpeg(img)  # Encode as JPEG, as done in RLDS dataset builder
    img = tf.io.decode_image(img, expand_animations=False, dtype=tf.uint8)  # Immediately decode back
    img = tf.image.resize(img, (size, size), method="lanczos3", antialias=True)
    img = tf.cast(tf.clip_by_value(tf.round(img), 0, 255), tf.uint8)
    return img.numpy()


def main(src: str, dst: str) -> None:
    import tensorflow as tf

    given = np.load(src)
    out = {}
    for i, img in enumerate(given["frames"]):
        decoded = tf.io.decode_image(tf.image.encode_jpeg(img), expand_animations=False, dtype=tf.uint8).numpy()
        out[f"decoded_{i}"] = decoded
        for s in given["sizes"].tolist():
            out[f"resized_{i}_{s}"] = tf.image.resize(decoded, (s, s), method="lanczos3", antialias=True).numpy()
            out[f"frame_{i}_{s}"] = openvla_resize_image(tf, img, s)
    np.savez(dst, **out)


if __name__ == "__main__":
    main(*sys.argv[1:3])
