"""data.py: everything the model learns from, on its way from disk to a training batch.

    python data.py --make-toy DIR [--demos-per-task N]    # toy demos as LIBERO HDF5 (default 100 per task)
    python data.py --stats DIR [DIR ...] [--filter-noops]  # dataset_statistics.json content of suites

Read top to bottom:
  1. dataset statistics and action normalisation (OpenVLA's BOUNDS_Q99, its gripper convention, the
     no-op rule of its regenerated LIBERO data)
  2. the image pipeline shared by training and evaluation (crop, resize, colour jitter, per-tower
     normalisation), and before it the LIBERO camera frames' JPEG round trip and Lanczos resize, computed as
     TensorFlow computes them
  3. writing LIBERO-layout HDF5 files, and the toy demos (`make_toy_demos`); the toy world itself
     (tasks, expert, renderer, environment, benchmark) lives in toy_world.py
  4. readers: `LiberoSuite` (official and OpenVLA no_noops HDF5 layouts) and `LeRobotDataset` (GR00T's
     LeRobot v2.0 layout), both lazy: actions in memory, images read on demand
  5. the banks of paper sec. 3.2.2: the demo-level target/context split, `TargetBank` (one batch from
     all target suites) and `ContextBank` (b_C samples from each context task every K steps)

What it leaves out: TFDS/RLDS (OpenVLA's loader; we read the HDF5 files it was built from), replaying
demos in the simulator (OpenVLA's no_noops regeneration replays without no-ops and drops failed replays;
filtering here only drops the transitions), proprioception and wrist images (the model reads one camera).

References: OpenVLA `prismatic/vla/datasets/rlds/utils/data_utils.py` (statistics, BOUNDS_Q99 normalisation),
`prismatic/vla/datasets/rlds/oxe/transforms.py` (LIBERO's gripper), `vla-scripts/finetune.py` and
`prismatic/vla/datasets/rlds/dataset.py` (augmentation), `experiments/robot/openvla_utils.py` (centre crop),
`experiments/robot/libero/libero_utils.py` (camera frames),
`experiments/robot/libero/regenerate_libero_dataset.py` (the no-op rule); TensorFlow's
`scale_and_translate_op.cc`, `sampling_kernels.h` and `decode_image_op.cc`; libjpeg-turbo's `jccolor.c`,
`jcsample.c`, `jfdctint.c`, `jcdctmgr.c`, `jddctmgr.c`, `jidctfst.c` (and `simd/x86_64/jidctfst-sse2.asm`),
`jdsample.c`, `jdcolor.c`; LIBERO's HDF5 demos; LeRobot's v2 dataset layout (GR00T's auxiliary data); paper
sec. 3.2.2 "Data Banks", "Training Protocols" (K = 200, b_C = 32); docs/design.md.

Shape legend: B batch, N transitions, T steps of one demo, A action dims (7 one arm, 14 two),
H W image size, S model image size.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import h5py
import numpy as np
import torch
import torch.nn.functional as F

import loading
import toy_world
from anp import Y_WIDTH

__all__ = [  # the public API (the toy world's names live in toy_world)
    "DataError", "GRIPPER_DIMS", "compute_statistics", "normalize_actions", "unnormalize_actions", "gripper_to_model",
    "noop_keep_mask", "dataset_statistics", "preprocess_images", "write_libero_hdf5", "make_toy_demos", "Sample",
    "Episode", "LiberoSuite", "LeRobotDataset", "instruction_from_file_name", "open_toy_datasets", "close_files",
    "DatasetView", "split_demos", "check_disjoint", "Batch", "TargetBank", "ContextBank"]


class DataError(ValueError):
    """Bad input: a one-line message naming the file (and key) and what was expected."""


# ----------------------------------------------------------------------------------------------------
# 1. Statistics, normalisation, gripper convention, no-ops (OpenVLA's data_utils.py, regenerate_libero_dataset.py)

GRIPPER_DIMS = {7: (6,), 14: (6, 13)}  # gripper entries of one- and two-arm actions
NORM_EPS = 1e-8  # BOUNDS_Q99: 2 * (x - q01) / (q99 - q01 + 1e-8) - 1
QUANTILES = (0.01, 0.99)  # q01 / q99: numpy quantile over all transitions (linear interpolation)
NOOP_THRESHOLD = 1e-4  # OpenVLA's regenerate_libero_dataset.py: norm(a[:-1]) < 1e-4 is "no motion"


def gripper_dims_for(width: int) -> tuple:
    if width not in GRIPPER_DIMS:
        raise DataError(f"action width {width}: expected one of {sorted(GRIPPER_DIMS)} (one arm or two)")
    return GRIPPER_DIMS[width]


def compute_statistics(actions: np.ndarray, num_trajectories: int, gripper_dims=None) -> dict:
    """OpenVLA's per-dataset statistics of (N, A) actions in model convention; mask false on grippers."""
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or len(a) == 0:
        raise DataError(f"statistics: actions of shape {a.shape}, expected (N > 0, A)")
    dims = gripper_dims_for(a.shape[1]) if gripper_dims is None else tuple(gripper_dims)
    mask = [d not in dims for d in range(a.shape[1])]
    q01, q99 = np.quantile(a, QUANTILES, axis=0)
    return {"action": {"mean": _floats(a.mean(0)), "std": _floats(a.std(0)), "min": _floats(a.min(0)),
                       "max": _floats(a.max(0)), "q01": _floats(q01), "q99": _floats(q99), "mask": mask},
            "num_transitions": int(len(a)), "num_trajectories": int(num_trajectories)}


def _floats(v) -> list:  # JSON-ready
    return [float(x) for x in v]


def _bounds(action_stats: dict, width: int):
    s = action_stats.get("action", action_stats)  # accept a key's value or its "action" entry
    q01, q99 = np.asarray(s["q01"]), np.asarray(s["q99"])
    if q01.shape != (width,):
        raise DataError(f"statistics: {q01.size} action dims, the actions have {width}")
    mask = np.asarray(s.get("mask", [True] * width), dtype=bool)
    return q01, q99, mask, np.asarray(s["min"]) == np.asarray(s["max"])


def normalize_actions(actions: np.ndarray, action_stats: dict) -> np.ndarray:  # (..., A) -> (..., A) in [-1, 1]
    """BOUNDS_Q99 where mask is true; untouched where false (the gripper); dims with min == max -> 0
    (OpenVLA's "map unused action dimensions to 0", applied after the mask, to every dim)."""
    a = np.asarray(actions, dtype=np.float64)
    q01, q99, mask, constant = _bounds(action_stats, a.shape[-1])
    out = np.where(mask, np.clip(2 * (a - q01) / (q99 - q01 + NORM_EPS) - 1, -1, 1), a)
    return np.where(constant, 0.0, out).astype(np.float32)


def unnormalize_actions(actions: np.ndarray, action_stats: dict) -> np.ndarray:  # (..., A) -> (..., A)
    """0.5 * (a + 1) * (q99 - q01) + q01 where mask is true (no epsilon, as upstream); else untouched."""
    a = np.asarray(actions, dtype=np.float64)
    q01, q99, mask, _ = _bounds(action_stats, a.shape[-1])
    return np.where(mask, 0.5 * (a + 1) * (q99 - q01) + q01, a).astype(np.float32)


def gripper_to_model(actions: np.ndarray) -> np.ndarray:  # (T, A) LIBERO convention -> model convention
    """LIBERO's -1 open / +1 close -> OpenVLA's 1 open / 0 close: clip to [0, 1], then 1 - g."""
    out = np.array(actions, dtype=np.float32)
    for d in gripper_dims_for(out.shape[1]):
        out[:, d] = 1.0 - np.clip(out[:, d], 0.0, 1.0)
    return out


def noop_keep_mask(actions: np.ndarray) -> np.ndarray:  # (T, A) LIBERO convention -> (T,) bool, True = kept
    """OpenVLA's no-op rule: drop an action whose motion entries have norm < 1e-4 and whose gripper
    entries equal those of the last KEPT action; with nothing kept yet, the norm test alone decides."""
    actions = np.asarray(actions)
    grip = list(gripper_dims_for(actions.shape[1]))
    motion = np.delete(actions, grip, axis=1)
    keep, last = np.zeros(len(actions), dtype=bool), None
    for t, a in enumerate(actions):
        still = np.linalg.norm(motion[t]) < NOOP_THRESHOLD
        if not (still and (last is None or np.array_equal(a[grip], last[grip]))):
            keep[t], last = True, a
    return keep


def dataset_statistics(datasets) -> dict:
    """{dataset name: statistics}: the content of dataset_statistics.json (OpenVLA layout)."""
    return {d.name: d.statistics() for d in datasets}


# ----------------------------------------------------------------------------------------------------
# 2. Image pipeline: OpenVLA's, pixel for pixel, shared by training and evaluation
#
#   uint8 (B, H, W, 3) upright
#     -> crop of 0.9 area (random at training, centred at evaluation), bilinear, back to H x W: TF's
#        crop_and_resize with a fractional box (dlimp's random_resized_crop; openvla_utils.crop_and_resize)
#     -> colour jitter (training only; dlimp's augment_image), then back to uint8 as TF converts
#     -> resize to the tower's S x S if the frame is not that size: PIL bicubic on uint8, as
#        PrismaticImageProcessor does ("resize-naive"; a no-op for the 224 px LIBERO frames)
#     -> [0, 1], normalised once per tower

CROP_AREA = 0.9  # random-resized-crop scale at training; the same area, centred, at evaluation
BRIGHTNESS, CONTRAST, SATURATION, HUE = 0.2, (0.8, 1.2), (0.8, 1.2), 0.05  # OpenVLA's image_augment_kwargs
LIBERO_IMAGE_SIZE = 224  # the towers' input; resize_image(img, (224, 224)) in run_libero_eval.py
JPEG_QUALITY = 95  # tf.image.encode_jpeg's default, "as done in RLDS dataset builder" (libero_utils.resize_image)


def rotate_180(img: np.ndarray) -> np.ndarray:  # (H, W, 3) -> (H, W, 3)
    """robosuite renders upside down (OpenGL's bottom-left origin); get_libero_image: img[::-1, ::-1]."""
    return np.ascontiguousarray(img[::-1, ::-1])


# OpenVLA's resize_image (experiments/robot/libero/libero_utils.py) runs TensorFlow on every camera frame:
#
#   tf.image.encode_jpeg(img)                  quality 95, 4:2:0 chroma (its defaults), libjpeg-turbo
#   tf.io.decode_image(..., dtype=tf.uint8)    libjpeg-turbo with the *fast* integer IDCT and fancy upsampling
#   tf.image.resize(..., "lanczos3", antialias=True)    scale_and_translate_op.cc, float32
#   tf.cast(tf.clip_by_value(tf.round(img), 0, 255), tf.uint8)
#
# TensorFlow is no dependency here, so both steps are written out in numpy as its C code computes them, bit for
# bit (tests/test_data.py checks against TensorFlow itself). The JPEG round trip needs no codec: entropy coding
# is lossless, so the image that comes back is fixed by the quantised DCT coefficients, and those follow from
# libjpeg-turbo's integer arithmetic, copied here. PIL cannot stand in: its encoder writes the same coefficients,
# but its decoder always uses the accurate IDCT (JDCT_ISLOW), where decode_image asks for JDCT_IFAST.

JPEG_LUMA_QUANT = np.array([  # ITU-T T.81 Annex K.1, natural order (libjpeg jcparam.c std_luminance_quant_tbl)
    16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56,
    14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113, 92,
    49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99]).reshape(8, 8)
JPEG_CHROMA_QUANT = np.full((8, 8), 99)  # Annex K.2 (std_chrominance_quant_tbl): 99 outside the top-left corner
JPEG_CHROMA_QUANT[:4, :4] = [[17, 18, 24, 47], [18, 21, 26, 66], [24, 26, 56, 99], [47, 66, 99, 99]]
IFAST_AAN_SCALES = np.array([  # jddctmgr.c aanscales: cos(k pi / 16) sqrt(2) products, scaled by 2^14
    16384, 22725, 21407, 19266, 16384, 12873, 8867, 4520, 22725, 31521, 29692, 26722, 22725, 17855, 12299, 6270,
    21407, 29692, 27969, 25172, 21407, 16819, 11585, 5906, 19266, 26722, 25172, 22654, 19266, 15137, 10426, 5315,
    16384, 22725, 21407, 19266, 16384, 12873, 8867, 4520, 12873, 17855, 16819, 15137, 12873, 10114, 6967, 3552,
    8867, 12299, 11585, 10426, 8867, 6967, 4799, 2446, 4520, 6270, 5906, 5315, 4520, 3552, 2446, 1247]).reshape(8, 8)
YCC_BITS = 16  # jccolor.c / jdcolor.c SCALEBITS: colour conversion in 16.16 fixed point


def _fix(x: float, bits: int) -> int:  # libjpeg's FIX(x): x in fixed point, rounded
    return int(x * (1 << bits) + 0.5)


def _descale(x: np.ndarray, n: int) -> np.ndarray:  # jdct.h DESCALE: divide by 2^n, rounding half up
    return (x + (1 << (n - 1))) >> n


def jpeg_quant_table(base: np.ndarray, quality: int) -> np.ndarray:  # (8, 8) -> (8, 8) quantiser steps
    """jcparam.c: jpeg_quality_scaling, then jpeg_add_quant_table with force_baseline (steps in 1..255)."""
    scale = 5000 // quality if quality < 50 else 200 - 2 * quality
    return np.clip((base * scale + 50) // 100, 1, 255)


def _fdct_islow_1d(d: list, last: bool) -> list:  # 8 arrays -> 8 arrays: one pass of jfdctint.c
    CONST_BITS, PASS1_BITS = 13, 2
    n = CONST_BITS + PASS1_BITS if last else CONST_BITS - PASS1_BITS
    t0, t7, t1, t6 = d[0] + d[7], d[0] - d[7], d[1] + d[6], d[1] - d[6]
    t2, t5, t3, t4 = d[2] + d[5], d[2] - d[5], d[3] + d[4], d[3] - d[4]
    t10, t13, t11, t12 = t0 + t3, t0 - t3, t1 + t2, t1 - t2
    o = [None] * 8
    if last:
        o[0], o[4] = _descale(t10 + t11, PASS1_BITS), _descale(t10 - t11, PASS1_BITS)
    else:
        o[0], o[4] = (t10 + t11) << PASS1_BITS, (t10 - t11) << PASS1_BITS
    z1 = (t12 + t13) * 4433  # FIX_0_541196100
    o[2], o[6] = _descale(z1 + t13 * 6270, n), _descale(z1 - t12 * 15137, n)
    z1, z2, z3, z4 = t4 + t7, t5 + t6, t4 + t6, t5 + t7
    z5 = (z3 + z4) * 9633  # FIX_1_175875602
    t4, t5, t6, t7 = t4 * 2446, t5 * 16819, t6 * 25172, t7 * 12299
    z1, z2, z3, z4 = z1 * -7373, z2 * -20995, z3 * -16069 + z5, z4 * -3196 + z5
    o[7], o[5] = _descale(t4 + z1 + z3, n), _descale(t5 + z2 + z4, n)
    o[3], o[1] = _descale(t6 + z2 + z3, n), _descale(t7 + z1 + z4, n)
    return o


def _idct_ifast_1d(d: list) -> list:  # 8 int16 arrays -> 8 int16 arrays: one pass of the fast integer IDCT
    """jidctfst.c's AA&N butterfly as libjpeg-turbo's x86-64 code (simd/x86_64/jidctfst-sse2.asm) runs it:
    16-bit lanes that wrap around, and each product by c / 256 as pmulhw((v << 2), c << 6), i.e. floor(v c / 256)
    (jidctfst.c's MULTIPLY drops the fraction too). Only blocks of extreme contrast ever wrap."""
    def mul(v, c):  # pmulhw: the high half of the 32-bit product
        return ((v.astype(np.int32) * (c << 6)) >> 16).astype(np.int16)
    F_1_414, F_1_847, F_1_082, MF_1_613 = 362, 473, 277, -(669 - 256)  # FIX(x) with 8 fraction bits
    t10, t11, t13 = d[0] + d[4], d[0] - d[4], d[2] + d[6]
    t12 = mul((d[2] - d[6]) << 2, F_1_414) - t13
    t0, t3, t1, t2 = t10 + t13, t10 - t13, t11 + t12, t11 - t12
    z13, z10, z11, z12 = d[5] + d[3], d[5] - d[3], d[1] + d[7], d[1] - d[7]
    t7, t11 = z11 + z13, mul((z11 - z13) << 2, F_1_414)
    z5 = mul((z10 << 2) + (z12 << 2), F_1_847)
    t10 = mul(z12 << 2, F_1_082) - z5
    t12 = mul(z10 << 2, MF_1_613) - z10 + z5  # -2.613 z10 + z5, split so the constant fits 16 bits
    t6 = t12 - t7
    t5 = t11 - t6
    t4 = t10 + t5
    return [t0 + t7, t1 + t6, t2 + t5, t3 - t4, t3 + t4, t2 - t5, t1 - t6, t0 - t7]


def _jpeg_code_blocks(samples: np.ndarray, q: np.ndarray) -> np.ndarray:  # (8, 8, N) uint8-range -> (8, 8, N)
    """Encode then decode 8 x 8 blocks (axes: row, column, block), as libjpeg-turbo does: accurate integer FDCT
    (jfdctint.c), quantisation by reciprocal multiplication (jcdctmgr.c compute_reciprocal / quantize), then
    dequantisation with the AA&N-scaled table and the fast integer IDCT (jddctmgr.c, jidctfst.c)."""
    x = samples.astype(np.int32) - 128  # convsamp: centred on CENTERJSAMPLE
    x = np.stack(_fdct_islow_1d([x[:, k] for k in range(8)], last=False), axis=1)  # rows
    ws = np.stack(_fdct_islow_1d([x[k] for k in range(8)], last=True), axis=0)  # columns; DCT x 8
    # quantize: round(|ws| / (8 q)) with ties away from zero, computed as ((|ws| + c) * recip) >> r
    divisor = (q * 8).astype(np.int64)
    r = 16 + np.frexp(divisor)[1] - 1  # sizeof(DCTELEM) * 8 + flss(divisor) - 1; DCTELEM is 16-bit with SIMD
    recip, rem = np.divmod(np.int64(1) << r, divisor)
    c = divisor // 2
    power_of_two = rem == 0
    recip, r = np.where(power_of_two, recip >> 1, recip), np.where(power_of_two, r - 1, r)
    c = np.where(~power_of_two & (rem <= divisor // 2), c + 1, c)
    recip = np.where(~power_of_two & (rem > divisor // 2), recip + 1, recip)
    coef = np.sign(ws) * (((np.abs(ws).astype(np.int64) + c[..., None]) * recip[..., None]) >> r[..., None])
    # decode: coef x (q x aanscale / 2^12), columns then rows, then / 2^5 (PASS1_BITS + 3), + 128, clamped
    mult = _descale(q * IFAST_AAN_SCALES, 14 - 2)  # CONST_BITS - IFAST_SCALE_BITS
    x = (coef * mult[..., None]).astype(np.int16)  # pmullw: the low 16 bits
    x = np.stack(_idct_ifast_1d([x[k] for k in range(8)]), axis=0)  # columns
    x = np.stack(_idct_ifast_1d([x[:, k] for k in range(8)]), axis=1)  # rows
    return np.clip(x >> 5, -128, 127).astype(np.int32) + 128  # PASS1_BITS + 3; packsswb saturates, + 128


def _jpeg_code_plane(plane: np.ndarray, q: np.ndarray) -> np.ndarray:  # (h, w), both multiples of 8 -> (h, w)
    h, w = plane.shape
    blocks = plane.reshape(h // 8, 8, w // 8, 8).transpose(1, 3, 0, 2).reshape(8, 8, -1)
    out = _jpeg_code_blocks(blocks, q)
    return out.reshape(8, 8, h // 8, w // 8).transpose(2, 0, 3, 1).reshape(h, w)


def jpeg_round_trip(img: np.ndarray, quality: int = JPEG_QUALITY) -> np.ndarray:  # (H, W, 3) -> (H, W, 3) uint8
    """tf.io.decode_image(tf.image.encode_jpeg(img, quality), dtype=tf.uint8): baseline JPEG, YCbCr 4:2:0.

    Encoder (jccolor.c, jcsample.c, jcprepct.c): RGB -> YCbCr in fixed point; chroma averaged over 2 x 2 with
    the alternating bias 1, 2; every plane padded by repeating its last row and column to whole blocks.
    Decoder (jdsample.c h2v2_fancy_upsample, jdcolor.c): chroma back to full size with the 9/16, 3/16, 3/16,
    1/16 triangle filter (rounding bias 8 and 7), edges repeated; YCbCr -> RGB in fixed point, clamped."""
    H, W, _ = img.shape
    ceil = lambda a, b: -(-a // b)
    r, g, b = (img[..., k].astype(np.int32) for k in range(3))
    half, centre = 1 << (YCC_BITS - 1), 128 << YCC_BITS
    f = lambda x: _fix(x, YCC_BITS)
    y = (f(0.299) * r + f(0.587) * g + f(0.114) * b + half) >> YCC_BITS
    cb = (-f(0.16874) * r - f(0.33126) * g + f(0.5) * b + centre + half - 1) >> YCC_BITS
    cr = (f(0.5) * r - f(0.41869) * g - f(0.08131) * b + centre + half - 1) >> YCC_BITS

    y = _jpeg_code_plane(np.pad(y, ((0, ceil(H, 8) * 8 - H), (0, ceil(W, 8) * 8 - W)), mode="edge"),
                         jpeg_quant_table(JPEG_LUMA_QUANT, quality))[:H, :W]
    h2, w2 = ceil(H, 2), ceil(W, 2)  # the chroma planes' real size
    cw = ceil(W, 16) * 8  # chroma columns coded: whole blocks of the 16-pixel MCU
    bias = np.tile([1, 2], cw // 2)
    q = jpeg_quant_table(JPEG_CHROMA_QUANT, quality)
    chroma = []
    for c in (cb, cr):
        c = np.pad(c, ((0, 2 * h2 - H), (0, 2 * cw - W)), mode="edge")
        c = (c[0::2, 0::2] + c[0::2, 1::2] + c[1::2, 0::2] + c[1::2, 1::2] + bias) >> 2
        c = _jpeg_code_plane(np.pad(c, ((0, ceil(H, 16) * 8 - h2), (0, 0)), mode="edge"), q)[:h2, :w2]
        if w2 > 2:  # h2v2_fancy_upsample: each output pixel 3/4 the nearer, 1/4 the farther sample, per axis
            e = np.pad(c, 1, mode="edge")
            cols = np.empty((2 * h2, w2 + 2), np.int32)
            cols[0::2], cols[1::2] = 3 * e[1:-1] + e[:-2], 3 * e[1:-1] + e[2:]  # the row above, the row below
            c = np.empty((2 * h2, 2 * w2), np.int32)
            c[:, 0::2] = (3 * cols[:, 1:-1] + cols[:, :-2] + 8) >> 4
            c[:, 1::2] = (3 * cols[:, 1:-1] + cols[:, 2:] + 7) >> 4
        else:  # libjpeg-turbo falls back to plain replication for chroma 2 samples wide or less
            c = c.repeat(2, axis=0).repeat(2, axis=1)
        chroma.append(c[:H, :W] - 128)
    cb, cr = chroma
    red = y + ((f(1.402) * cr + half) >> YCC_BITS)
    green = y + ((-f(0.34414) * cb + half - f(0.71414) * cr) >> YCC_BITS)
    blue = y + ((f(1.772) * cb + half) >> YCC_BITS)
    return np.clip(np.stack([red, green, blue], axis=-1), 0, 255).astype(np.uint8)


# Lanczos-3 as scale_and_translate_op.cc computes it (ComputeSpansCore, GatherRows, GatherColumns): output pixel
# x samples the input at (x + 0.5) / scale, the kernel is widened by 1 / scale when shrinking (antialias), the
# weights are normalised to sum 1; rows first, then columns, every product and sum rounded to float32.
LANCZOS_RADIUS = np.float32(3.0)  # sampling_kernels.h CreateLanczos3Kernel
LANCZOS_PI = np.float32(3.14159265359)  # sampling_kernels.h kPI, a float constant


@lru_cache(maxsize=1)
def _c_sinf():
    """The C library's sinf, which the kernel's std::sin(float) calls. Its result is not always the correctly
    rounded one (see docs/design.md), and one ulp in one weight moves every normalised weight of its row."""
    import ctypes
    import ctypes.util

    try:
        sinf = ctypes.CDLL(ctypes.util.find_library("m")).sinf
    except (OSError, AttributeError, TypeError):
        return None  # no C library to load: sin in float64, rounded to float32
    sinf.restype, sinf.argtypes = ctypes.c_float, [ctypes.c_float]
    return sinf


def _sinf(x: np.ndarray) -> np.ndarray:  # float32 -> float32
    sinf = _c_sinf()
    if sinf is None:
        return np.sin(x.astype(np.float64)).astype(np.float32)
    return np.array([sinf(v) for v in x.ravel().tolist()], np.float32).reshape(x.shape)


def lanczos3_kernel(x: np.ndarray) -> np.ndarray:  # float32 -> float32, sampling_kernels.h LanczosKernelFunc
    """3 sin(pi x) sin(pi x / 3) / (pi x)^2 for |x| <= 3, 1 near 0, else 0; float32 operation by operation."""
    x = np.abs(x.astype(np.float32))
    px = LANCZOS_PI * x
    num = (LANCZOS_RADIUS * _sinf(px)) * _sinf(px / LANCZOS_RADIUS)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = num / ((LANCZOS_PI * LANCZOS_PI) * x * x)
    v = np.where(x.astype(np.float64) <= 1e-3, np.float32(1.0), v)  # C compares in double
    return np.where(x > LANCZOS_RADIUS, np.float32(0.0), v).astype(np.float32)


@lru_cache(maxsize=None)
def lanczos3_spans(in_size: int, out_size: int) -> tuple:  # -> starts (out,) int, weights (out, span) float32
    """ComputeSpansCore with translate 0 and antialias: the first input index and the normalised weights of each
    output index (zero-padded to the longest span). With translate 0 every sample falls inside the input and no
    weight sum comes near 0, so the C code's two guards for those cases never act and are left out."""
    f32 = np.float32
    scale = f32(out_size) / f32(in_size)  # image_ops_impl.py: float32 sizes divided
    inv_scale = f32(1.0 / np.float64(scale))  # 1.0 / scale in double, stored as float
    kernel_scale = max(inv_scale, f32(1.0))  # widen only when shrinking
    support = LANCZOS_RADIUS * kernel_scale
    span = min(2 * int(np.ceil(support)) + 1, in_size)
    sample = (np.arange(out_size).astype(f32) + f32(0.5)) * inv_scale  # pixel centres into input coordinates
    start = np.clip(np.ceil((sample - support) - f32(0.5)).astype(np.int64), 0, in_size - 1)
    end = np.clip(np.floor((sample + support) - f32(0.5)).astype(np.int64), 0, in_size - 1) + 1
    source = start[:, None] + np.arange(span)  # (out, span)
    pos = (source.astype(f32) + f32(0.5)) - sample[:, None]
    weights = np.where(source < end[:, None], lanczos3_kernel(pos * (f32(1.0) / kernel_scale)), f32(0.0))
    total = np.zeros(out_size, f32)
    for k in range(span):  # summed in order, as the C loop does
        total = total + weights[:, k]
    return start, weights * (f32(1.0) / total)[:, None]


def lanczos3_resize(img: np.ndarray, size: int) -> np.ndarray:  # (H, W, C) uint8 -> (S, S, C) float32
    """tf.image.resize(img, (size, size), method="lanczos3", antialias=True), before any rounding."""
    H, W, _ = img.shape
    out = img.astype(np.float32)
    for axis, n in ((0, H), (1, W)):  # GatherRows, then GatherColumns
        start, weights = lanczos3_spans(n, size)
        acc = np.float32(0.0)
        for k in range(weights.shape[1]):  # acc += w * x, tap by tap; a padded tap adds 0 * x = +0
            taken = np.take(out, np.minimum(start + k, n - 1), axis=axis)
            acc = acc + weights[:, k].reshape((-1, 1, 1) if axis == 0 else (1, -1, 1)) * taken
        out = acc
    return out


def jpeg_lanczos_resize(img: np.ndarray, size: int, quality: int = JPEG_QUALITY) -> np.ndarray:  # -> (S, S, 3)
    """OpenVLA's resize_image: the JPEG round trip (the RLDS training images were JPEG-encoded), the
    antialiased lanczos3 resize to the model's input size, then round half to even, clip, uint8. Equal to
    TensorFlow's result bit for bit, also when the frame is already `size` (TensorFlow resamples it anyway)."""
    if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3):
        raise DataError(f"camera frame: expected a uint8 (H, W, 3) array, got "
                        f"{getattr(img, 'dtype', type(img).__name__)} {getattr(img, 'shape', '')}")
    out = lanczos3_resize(jpeg_round_trip(img, quality), size)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def libero_frame(rendered: np.ndarray, size: int = LIBERO_IMAGE_SIZE) -> np.ndarray:  # (H, W, 3) -> (S, S, 3)
    """A LIBERO camera frame as rendered (upside down) -> the image the policy sees: rotated, JPEG round trip,
    Lanczos to `size` (get_libero_image, then resize_image). Evaluation and LiberoSuite both call this, so
    a demo frame reaches the model exactly as a live one does."""
    return jpeg_lanczos_resize(rotate_180(rendered), size)


def _rgb_to_hsv(x: torch.Tensor) -> torch.Tensor:  # (B, 3, H, W) in [0, 1] -> (B, 3, H, W) h, s, v in [0, 1]
    r, g, b = x.unbind(1)
    v, _ = x.max(1)
    delta = v - x.min(1).values
    s = torch.where(v > 0, delta / v.clamp_min(1e-12), torch.zeros_like(v))
    d = delta.clamp_min(1e-12)
    h = torch.where(v == r, (g - b) / d, torch.where(v == g, 2 + (b - r) / d, 4 + (r - g) / d))
    h = torch.where(delta > 0, (h / 6) % 1.0, torch.zeros_like(h))
    return torch.stack([h, s, v], 1)


def _hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:  # (B, 3, H, W) -> (B, 3, H, W)
    h, s, v = hsv.unbind(1)
    i = torch.floor(h * 6)
    f = h * 6 - i
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    sector = (i.long() % 6).unsqueeze(0)  # (1, B, H, W): which sixth of the hue circle

    def pick(*candidates):  # the channel's value in each sector
        return torch.stack(candidates).gather(0, sector)[0]

    return torch.stack([pick(v, q, p, p, t, v), pick(t, v, v, q, p, p), pick(p, p, t, v, v, q)], 1)


def _colour_jitter(x: torch.Tensor, generator) -> torch.Tensor:  # (B, 3, H, W) -> (B, 3, H, W)
    """TF's random_brightness / contrast / saturation / hue in OpenVLA's order, one factor per image,
    clipped to [0, 1] after each (dlimp's augment_image)."""
    def u(lo, hi):  # (B, 1, 1, 1) uniform factors
        return lo + (hi - lo) * torch.rand(x.shape[0], 1, 1, 1, generator=generator)

    x = (x + u(-BRIGHTNESS, BRIGHTNESS)).clamp(0, 1)
    mean = x.mean((2, 3), keepdim=True)  # tf.image.adjust_contrast: per image and channel
    x = ((x - mean) * u(*CONTRAST) + mean).clamp(0, 1)
    hsv = _rgb_to_hsv(x)
    h = (hsv[:, :1] + u(-HUE, HUE)) % 1.0
    s = (hsv[:, 1:2] * u(*SATURATION)).clamp(0, 1)
    return _hsv_to_rgb(torch.cat([h, s, hsv[:, 2:]], 1)).clamp(0, 1)


def _uint8_images(images) -> np.ndarray:  # -> (B, H, W, 3) uint8
    arr = images.numpy() if isinstance(images, torch.Tensor) else np.asarray(images)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[-1] != 3:
        raise DataError(f"images: {arr.dtype} {tuple(arr.shape)}, expected uint8 (B, H, W, 3) or (H, W, 3)")
    return arr


def to_float(u8: torch.Tensor) -> torch.Tensor:
    """tf.image.convert_image_dtype(uint8 -> float32): a cast times 1 / 255 (a product, not a quotient)."""
    return u8.float() * (1.0 / 255)


def to_uint8(x: torch.Tensor) -> torch.Tensor:
    """tf.image.convert_image_dtype(float32 -> uint8, saturate=True): x * 255.5, clipped, truncated."""
    return (x * 255.5).clamp(0, 255).to(torch.uint8)


def crop_and_resize(x: torch.Tensor, boxes: torch.Tensor, out_hw: tuple) -> torch.Tensor:
    """tf.image.crop_and_resize, bilinear (crop_and_resize_op.cc): x (B, C, H, W) float32, boxes (B, 4) as
    fractions (y1, x1, y2, x2) -> (B, C, h, w). Output pixel i samples input coordinate
    y1 (H - 1) + i (y2 - y1) (H - 1) / (h - 1), interpolated between its two neighbours in the same float32
    order as TF's kernel. Indices are kept inside the image where TF would extrapolate (a box edge a
    rounding error past 1); the boxes used here never reach it."""
    B, C, H, W = x.shape
    h, w = out_hw
    y1, x1, y2, x2 = boxes.float().unbind(1)  # (B,) each

    def samples(a, b, n_in, n_out):  # -> floor index, ceil index, lerp weight, each (B, n_out)
        scale = (b - a) * (n_in - 1) / (n_out - 1)
        at = a[:, None] * (n_in - 1) + torch.arange(n_out, dtype=torch.float32)[None] * scale[:, None]
        lo = at.floor()
        return lo.long().clamp(0, n_in - 1), at.ceil().long().clamp(0, n_in - 1), at - lo

    top, bottom, y_lerp = samples(y1, y2, H, h)
    left, right, x_lerp = samples(x1, x2, W, w)

    # The four neighbours by two gathers each, rows then columns: the same values as indexing (b, row, col) at
    # once, which costs more (docs/benchmarks.md)
    def rows(r):  # (B, h) -> (B, C, h, W)
        return x.gather(2, r[:, None, :, None].expand(B, C, h, W))

    def cols(img, c):  # (B, C, h, W), (B, w) -> (B, C, h, w)
        return img.gather(3, c[:, None, None, :].expand(B, C, h, w))

    upper, lower = rows(top), rows(bottom)
    xl, yl = x_lerp[:, None, None, :], y_lerp[:, None, :, None]
    top_left, bottom_left = cols(upper, left), cols(lower, left)
    top_row = top_left + (cols(upper, right) - top_left) * xl
    bottom_row = bottom_left + (cols(lower, right) - bottom_left) * xl
    return top_row + (bottom_row - top_row) * yl


def crop_boxes(n: int, train: bool, generator: torch.Generator | None = None) -> torch.Tensor:  # -> (n, 4)
    """Boxes of CROP_AREA: side sqrt(0.9) of the frame in float32, as tf.sqrt computes it. At training dlimp's
    random_resized_crop(scale=[0.9, 0.9], ratio=[1, 1]) draws the offset uniformly in [0, 1 - side); at
    evaluation openvla_utils.crop_and_resize centres it at (1 - side) / 2."""
    side = torch.tensor(np.sqrt(np.float32(CROP_AREA)))  # correctly rounded, as TF's; torch.sqrt is an ulp off
    if train:
        offset = torch.rand(n, 2, generator=generator) * (1 - side)  # (n, 2): top, left
    else:
        offset = ((1 - side) / 2).expand(n, 2)
    return torch.cat([offset, offset + side], 1)


def pil_resize(images: np.ndarray, size: int) -> np.ndarray:  # (B, H, W, 3) uint8 -> (B, S, S, 3) uint8
    """PrismaticImageProcessor's resize: torchvision's resize of a PIL image, i.e. PIL's bicubic resize on
    uint8 (two separable passes, rounded to uint8 after each), aspect ratio not kept ("resize-naive")."""
    from PIL import Image

    return np.stack([np.asarray(Image.fromarray(img).resize((size, size), Image.BICUBIC)) for img in images])


def preprocess_images(images, size: int, means: list, stds: list, *, train: bool = False, center_crop: bool = True,
                      generator: torch.Generator | None = None) -> torch.Tensor:  # -> (B, 3 * towers, S, S)
    """uint8 upright images -> pixel values, the pipeline drawn at the top of this section."""
    arr = _uint8_images(images)
    if len(means) != len(stds) or not means:
        raise DataError(f"preprocess_images: {len(means)} means and {len(stds)} stds, expected one pair per tower")
    B, H, W, _ = arr.shape
    if train or center_crop:
        x = to_float(torch.from_numpy(np.array(arr, order="C")).permute(0, 3, 1, 2))  # (B, 3, H, W), a copy
        x = crop_and_resize(x, crop_boxes(B, train, generator), (H, W)).clamp(0, 1)
        if train:
            x = _colour_jitter(x, generator)
        arr = to_uint8(x).permute(0, 2, 3, 1).numpy()  # OpenVLA hands the processor uint8 images
    if (H, W) != (size, size):
        arr = pil_resize(arr, size)
    x = torch.from_numpy(np.array(arr, order="C")).permute(0, 3, 1, 2).float() / 255  # TVF.to_tensor
    towers = [(x - torch.tensor(m).view(1, 3, 1, 1)) / torch.tensor(s).view(1, 3, 1, 1) for m, s in zip(means, stds)]
    return torch.cat(towers, 1)  # (B, 3 * towers, S, S), DINO's channels first


# ----------------------------------------------------------------------------------------------------
# 3. Writing LIBERO-layout HDF5; the toy demos

IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")
TOY_ENV_NAME = "ToyEnv"  # env_args["env_name"] of make_toy_demos' files: frames the toy world rendered
IMAGE_COMPRESSION = "lzf"  # fast both ways; one chunk per frame so a random read decodes one frame


def write_libero_hdf5(path, demos: list, problem_info: dict | None = None, env_args: dict | None = None,
                      bddl_file_name: str = "") -> None:
    """Write demos in LIBERO's layout: data/demo_i/{obs/..., actions, states, robot_states, rewards, dones}.
    With `problem_info` the official file (data.attrs problem_info, env_args, bddl_file_name, num_demos,
    total); without, OpenVLA's regenerated no_noops layout (no attributes). Atomic: temp file, rename."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for i, demo in enumerate(demos):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = len(demo["actions"])  # robomimic's per-demo length
            for key, value in demo["obs"].items():
                value = np.asarray(value)
                image = key in IMAGE_KEYS
                g.create_dataset(f"obs/{key}", data=value, chunks=(1, *value.shape[1:]) if image else None,
                                 compression=IMAGE_COMPRESSION if image else None)
            for key in ("actions", "states", "robot_states", "rewards", "dones"):
                if key in demo:
                    g.create_dataset(key, data=np.asarray(demo[key]))
        if problem_info is not None:
            data.attrs["problem_info"] = json.dumps(problem_info)
            data.attrs["env_args"] = json.dumps(env_args or {})
            data.attrs["bddl_file_name"] = bddl_file_name
            data.attrs["num_demos"] = len(demos)
            data.attrs["total"] = int(sum(len(d["actions"]) for d in demos))
    os.replace(tmp, path)


def _toy_demo(record: dict) -> dict:
    """A recorded expert episode -> LIBERO's demo arrays (obs before each action, aligned with it)."""
    frames, n_arms = record["obs"], len(record["actions"][0]) // toy_world.ACTION_DIM

    def per_arm(key):  # (T, n_arms * width): both arms side by side, as in the 14-D action
        return np.stack([np.concatenate([o[f"robot{k}_{key}"] for k in range(n_arms)]) for o in frames])

    ee_pos = per_arm("eef_pos")
    ee_ori = np.zeros_like(ee_pos)  # axis-angle of the constant eef quaternion
    T = len(frames)
    rewards = np.zeros(T, dtype=np.uint8)
    rewards[-1] = 1  # LIBERO: reward and done only on the last (successful) step
    return {"obs": {"agentview_rgb": np.stack([o["agentview_image"] for o in frames]),
                    "eye_in_hand_rgb": np.stack([o["robot0_eye_in_hand_image"] for o in frames]),
                    "gripper_states": per_arm("gripper_qpos"), "joint_states": per_arm("joint_pos"),
                    "ee_pos": ee_pos, "ee_ori": ee_ori, "ee_states": np.concatenate([ee_pos, ee_ori], 1)},
            "actions": np.stack(record["actions"]), "states": np.stack(record["states"]),
            "robot_states": np.concatenate([per_arm("gripper_qpos"), ee_pos, per_arm("eef_quat")], 1),
            "rewards": rewards, "dones": rewards.copy()}


def make_toy_demos(out_dir, n_per_task: int = toy_world.TOY_DEMOS_PER_TASK, aux: bool = True,
                   progress: bool = True) -> None:
    """Expert demos of every toy task as LIBERO-layout HDF5: out_dir/<suite>/<task>_demo.hdf5 and
    out_dir/toy_aux/<task>_demo.hdf5. Demo layouts are fresh random ones (seeded per task), not the 50
    evaluation initial states, as in LIBERO."""
    from tqdm import tqdm

    suites = toy_world.TOY_SUITES + ((toy_world.TOY_AUX,) if aux else ())
    tasks = [task for suite in suites for task in toy_world.toy_benchmark(suite).tasks]
    bar = tqdm(total=len(tasks) * n_per_task, desc="toy demos", unit="demo", disable=not progress)
    for task in tasks:
        env = toy_world.ToyEnv(task, toy_world.TOY_IMAGE_SIZE)
        expert = toy_world.ToyExpert(toy_world.DEMO_NOISE, toy_world.task_seed(task, "expert"),
                                     toy_world.DEMO_GRIP_FLIP)
        rng = np.random.default_rng(toy_world.task_seed(task, "demo"))
        demos = []
        for _ in range(n_per_task):
            obs = env.set_init_state(toy_world.sample_state(task, rng))
            record = toy_world.run_expert(env, expert, toy_world.max_steps(task.suite), obs=obs)
            if not record["success"]:
                raise RuntimeError(f"{task.name}: the expert failed within {toy_world.max_steps(task.suite)} steps")
            demos.append(_toy_demo(record))
            bar.update()
        folder = Path(out_dir) / task.suite
        folder.mkdir(parents=True, exist_ok=True)
        env_args = {"type": 1, "env_name": TOY_ENV_NAME, "problem_name": task.name, "bddl_file": task.bddl_file,
                    "env_kwargs": {"camera_heights": toy_world.TOY_IMAGE_SIZE,
                                   "camera_widths": toy_world.TOY_IMAGE_SIZE}}
        problem_info = {"problem_name": task.name, "domain_name": "toy_world", "language_instruction": task.language}
        write_libero_hdf5(folder / f"{task.name}_demo.hdf5", demos, problem_info, env_args,
                          f"{task.problem_folder}/{task.bddl_file}")
    bar.close()
    (Path(out_dir) / "VERSION").write_text(f"{toy_world.TOY_WORLD_VERSION}\n")  # last: a half-made folder has none


# ----------------------------------------------------------------------------------------------------
# 4. Readers: actions in memory (needed for statistics anyway), images read lazily per batch

@dataclass
class Sample:
    image: np.ndarray  # (H, W, 3) uint8, upright
    instruction: str
    action: np.ndarray  # (A,) float32, model convention (gripper 1 open, 0 close)
    task: str
    dataset: str


@dataclass
class Episode:
    source: str  # the file holding it (HDF5 file, or the LeRobot video)
    key: str  # demo group ("demo_3") or LeRobot episode index
    task: str
    instruction: str
    frames: np.ndarray  # (T,) frame indices kept (no-op filtering drops some), into the stored sequence
    times: np.ndarray | None = None  # (T_stored,) LeRobot: the timestamp of each row, to find its video frame


class EpisodeDataset:
    """Common part of both readers: `actions` (N, A) and the (episode, frame) index of every transition
    in memory; `load` reads the images of a batch, grouped by episode."""

    name: str
    episodes: list

    def _index(self, episodes: list, actions: list) -> None:
        self.episodes = episodes
        self.actions = np.concatenate(actions).astype(np.float32)  # (N, A)
        self.action_dim = self.actions.shape[1]
        self.episode_of = np.concatenate([np.full(len(e.frames), i) for i, e in enumerate(episodes)])  # (N,)
        self.frame_of = np.concatenate([e.frames for e in episodes])  # (N,)
        self._statistics = None

    def __len__(self) -> int:
        return len(self.actions)

    def __getitem__(self, i: int) -> Sample:
        images, instructions, actions, tasks = self.load([i])
        return Sample(images[0], instructions[0], actions[0], tasks[0], self.name)

    def load(self, indices) -> tuple:  # -> images (n, H, W, 3) upright, instructions, actions (n, A), tasks
        idx = np.asarray(indices, dtype=int)
        pairs = list(zip(self.episode_of[idx].tolist(), self.frame_of[idx].tolist()))  # (episode, frame) each
        wanted: dict = {}
        for e, t in pairs:
            wanted.setdefault(e, set()).add(t)
        frames = {}
        for e, ts in wanted.items():  # one read per episode, its frames in increasing order
            ts = sorted(ts)
            frames.update(((e, t), img) for t, img in zip(ts, self._frames(self.episodes[e], np.array(ts))))
        eps = [self.episodes[e] for e, _ in pairs]
        return (np.stack([frames[p] for p in pairs]), [e.instruction for e in eps], self.actions[idx],
                [e.task for e in eps])

    def statistics(self) -> dict:
        if self._statistics is None:
            self._statistics = compute_statistics(self.actions, len(self.episodes))
        return self._statistics

    def _frames(self, episode: Episode, frames: np.ndarray) -> list:  # sorted unique -> n x (H, W, 3) upright
        raise NotImplementedError


# Open handles, per process (a forked DataLoader worker opens its own): (pid, path) -> h5py.File and
# (pid, path, key) -> h5py.Dataset. Looking a dataset up by path costs more than reading a frame of it
# (docs/benchmarks.md).
_H5_FILES: dict = {}
_H5_DATASETS: dict = {}
# Suites read and checked, per process: (the files with their mtime and size, filter_noops) -> what reading and
# checking their demos gave. Evaluating many memories in one process (controls.py) opens the same suites each
# time, and reading their demos' metadata costs about as much as a memory's rollouts (docs/benchmarks.md).
_SUITE_INDEX: dict = {}


def _h5(path: str) -> h5py.File:
    key = (os.getpid(), path)
    if key not in _H5_FILES:
        try:
            _H5_FILES[key] = h5py.File(path, "r")
        except OSError as e:
            raise DataError(f"{path}: not a readable HDF5 file ({str(e).splitlines()[0]}); "
                            f"expected a LIBERO *_demo.hdf5") from None
    return _H5_FILES[key]


def _h5_frames(path: str, key: str):
    k = (os.getpid(), path, key)
    if k not in _H5_DATASETS:
        _H5_DATASETS[k] = _h5(path)[key]
    return _H5_DATASETS[k]


def close_files() -> None:
    """Close the cached HDF5 handles of this process and forget the suites read (before rewriting a file, or at
    exit)."""
    for k in [k for k in _H5_DATASETS if k[0] == os.getpid()]:
        del _H5_DATASETS[k]
    for k in [k for k in _H5_FILES if k[0] == os.getpid()]:
        _H5_FILES.pop(k).close()
    _SUITE_INDEX.clear()


def _h5_dataset(path: str, f: h5py.File, key: str):
    if not isinstance(f.get(key), h5py.Dataset):
        raise DataError(f"{path}: missing dataset {key} (expected LIBERO's data/demo_i/... layout)")
    return f[key]


def instruction_from_file_name(path) -> str:
    """OpenVLA's no_noops files carry no attributes: the words after 'SCENE<k>_', before '_demo.hdf5'."""
    stem = Path(path).name.removesuffix(".hdf5").removesuffix("_demo")
    m = re.search(r"SCENE\d+_(.*)$", stem)
    return (m.group(1) if m else stem).replace("_", " ")


class LiberoSuite(EpisodeDataset):
    """A LIBERO suite: a directory of *_demo.hdf5 files (or one such file), official or no_noops layout.
    Images are stored as rendered (upside down) and come back as the policy sees them at evaluation: the
    simulator's frames through `libero_frame` (rotated, JPEG round trip, Lanczos to `image_size`; None
    keeps them at their stored size, rotated only), the toy world's rotated only, as its evaluation does.
    Actions come back in model convention."""

    def __init__(self, path, name: str | None = None, filter_noops: bool = False,
                 image_size: int | None = LIBERO_IMAGE_SIZE):
        path = Path(path)
        if path.is_dir():
            files = sorted(path.glob("*_demo.hdf5"))
            if not files:
                raise DataError(f"{path}: no *_demo.hdf5 files (expected a LIBERO suite directory)")
        elif path.is_file():
            files = [path]
        else:
            raise DataError(f"{path}: no such file or directory (expected a LIBERO suite directory)")
        self.name = name or (path.name if path.is_dir() else Path(path).name.removesuffix("_demo.hdf5"))
        self.filter_noops = filter_noops
        self.stored_shape, self.toy = None, None  # (H, W, 3) of every demo's frames; the toy world's files?
        key = (tuple((str(f), f.stat().st_mtime_ns, f.stat().st_size) for f in files), filter_noops)
        if key in _SUITE_INDEX:
            self.toy, self.stored_shape, episodes, actions = _SUITE_INDEX[key]
        else:
            episodes, actions = [], []
            for file in files:
                self._read_file(str(file), episodes, actions)
            _SUITE_INDEX[key] = self.toy, self.stored_shape, episodes, actions
        self._index(list(episodes), actions)
        self.image_size = None if self.toy else image_size
        self.image_shape = (image_size, image_size, 3) if self.image_size else self.stored_shape

    def _read_file(self, path: str, episodes: list, actions: list) -> None:
        f = _h5(path)
        if not isinstance(f.get("data"), h5py.Group):
            raise DataError(f"{path}: no group 'data' (expected LIBERO's data/demo_i layout)")
        attrs = f["data"].attrs
        try:
            toy = json.loads(attrs.get("env_args", "{}")).get("env_name") == TOY_ENV_NAME
        except (ValueError, AttributeError):
            raise DataError(f"{path}: data.attrs['env_args'] is not a JSON object") from None
        if self.toy is not None and toy != self.toy:
            raise DataError(f"{path}: toy-world and LIBERO demos in one suite (env_args env_name {TOY_ENV_NAME!r} "
                            f"in some files only)")
        self.toy = toy
        if "problem_info" in attrs:
            try:
                instruction = json.loads(attrs["problem_info"])["language_instruction"]
            except (ValueError, KeyError, TypeError):
                raise DataError(f"{path}: data.attrs['problem_info'] is not JSON with 'language_instruction'") from None
        else:
            instruction = instruction_from_file_name(path)
        demos = sorted((k for k in f["data"] if re.fullmatch(r"demo_\d+", k)), key=lambda k: int(k[5:]))
        if not demos:
            raise DataError(f"{path}: no data/demo_i groups")
        task = Path(path).name.removesuffix("_demo.hdf5")
        width = actions[0].shape[1] if actions else None
        for key in demos:
            a_key, i_key = f"data/{key}/actions", f"data/{key}/obs/agentview_rgb"
            a = _h5_dataset(path, f, a_key)[()]
            img = _h5_dataset(path, f, i_key)
            if a.ndim != 2 or len(a) == 0 or a.shape[1] not in GRIPPER_DIMS or (width and a.shape[1] != width):
                expected = f"(T, {width}) like the suite's other demos" if width else "(T, 7) or (T, 14), T > 0"
                raise DataError(f"{path}: {a_key} has shape {a.shape}, expected {expected}")
            width = a.shape[1]
            if not np.all(np.isfinite(a)):
                t = int(np.flatnonzero(~np.all(np.isfinite(a), axis=1))[0])
                raise DataError(f"{path}: {a_key} has NaN or infinite values (first at step {t}), expected finite")
            if img.dtype != np.uint8 or img.ndim != 4 or img.shape[-1] != 3 or len(img) != len(a):
                raise DataError(f"{path}: {i_key} is {img.dtype} {img.shape}, expected uint8 ({len(a)}, H, W, 3)")
            if self.stored_shape and img.shape[1:] != self.stored_shape:
                raise DataError(f"{path}: {i_key} frames are {img.shape[1:3]}, expected {self.stored_shape[:2]} "
                                f"like the suite's other demos")
            self.stored_shape = img.shape[1:]
            keep = noop_keep_mask(a) if self.filter_noops else np.ones(len(a), dtype=bool)
            episodes.append(Episode(path, key, task, instruction, np.flatnonzero(keep)))
            actions.append(gripper_to_model(a[keep]))

    def states(self, episode: Episode) -> np.ndarray:  # -> (T, S) at the episode's kept frames
        """data/demo_i/states: MuJoCo's flattened state in LIBERO files, ToyWorld's state vector in toy demos."""
        key = f"data/{episode.key}/states"
        states = _h5_dataset(episode.source, _h5(episode.source), key)[()]
        if states.ndim != 2 or len(states) <= episode.frames.max(initial=0):
            raise DataError(f"{episode.source}: {key} has shape {states.shape}, expected (T, S) with a row per step")
        return states[episode.frames]

    def _frames(self, episode: Episode, frames: np.ndarray) -> list:
        key = f"data/{episode.key}/obs/agentview_rgb"
        try:  # one read per frame: h5py's fancy indexing costs more than a chunk's decompression
            ds = _h5_frames(episode.source, key)
            if self.image_size:  # a JPEG and a resize per read: about a millisecond, not worth a cache of frames
                return [libero_frame(ds[int(t)], self.image_size) for t in frames]
            return [ds[int(t)][::-1, ::-1] for t in frames]  # undo the upside-down render only
        except OSError as e:
            raise DataError(f"{episode.source}: reading {key} failed ({str(e).splitlines()[0]})") from None


def open_toy_datasets(root, aux_setting: str = "none", filter_noops: bool = False) -> tuple:
    """({suite: LiberoSuite} for the four toy suites, {aux task: LiberoSuite}) from make_toy_demos' folder."""
    root = Path(root)
    missing = [s for s in toy_world.TOY_SUITES if not (root / s).is_dir()]
    if missing:
        raise DataError(f"{root}: no {', '.join(missing)} (run python data.py --make-toy {root})")
    suites = {s: LiberoSuite(root / s, filter_noops=filter_noops) for s in toy_world.TOY_SUITES}
    aux = {t: LiberoSuite(root / toy_world.TOY_AUX / f"{t}_demo.hdf5") for t in toy_world.aux_tasks(aux_setting)}
    return suites, aux


# GR00T action slices (meta/modality.json "action" keys), per arm: end-effector position (3),
# rotation (3), gripper (1). Single arm: single_panda_gripper.*; two arms: bimanual_panda_gripper.*.
GR00T_ARMS = {"single": (("end_effector_position", "end_effector_rotation", "gripper_close"),),
              "bimanual": (("left_arm_eef_pos", "left_arm_eef_rot", "left_gripper_close"),
                           ("right_arm_eef_pos", "right_arm_eef_rot", "right_gripper_close"))}
ARM_SLICE_WIDTHS = (3, 3, 1)
GR00T_GRIPPER_RANGE = (-1.0, 1.0)  # (open, close) values of gripper_close (unverified: robosuite's convention)


class LeRobotDataset(EpisodeDataset):
    """A LeRobot v2.0 dataset (GR00T's layout: meta/info.json, meta/modality.json, meta/episodes.jsonl,
    meta/tasks.jsonl, data/chunk-*/episode_*.parquet, videos/chunk-*/<video key>/episode_*.mp4).
    Actions: the arms' eef position, rotation and gripper slices, 7 or 14 wide, gripper mapped to LIBERO's
    convention by `gripper_range` and then to the model's; images: the video frame at each row's timestamp."""

    def __init__(self, root, name: str | None = None, video_key: str | None = None, arms=None,
                 gripper_range=GR00T_GRIPPER_RANGE, max_episodes: int | None = None):
        try:
            import pyarrow.parquet as pq
        except ImportError:
            raise DataError("LeRobotDataset needs pyarrow (pip install pyarrow)") from None
        root = Path(root)
        self.root, self.name = root, name or root.name
        info = self._json(root / "meta" / "info.json")
        for key in ("fps", "data_path", "video_path"):
            if key not in info:
                raise DataError(f"{root}/meta/info.json: no {key!r} (expected LeRobot v2.0's info)")
        modality = self._json(root / "meta" / "modality.json") if (root / "meta" / "modality.json").is_file() else {}
        tasks = {r["task_index"]: r["task"] for r in self._json(root / "meta" / "tasks.jsonl")}
        videos = modality.get("video") or {k: {"original_key": k} for k, v in info.get("features", {}).items()
                                           if v.get("dtype") == "video"}
        if not videos:
            raise DataError(f"{root}/meta: no video features (expected a camera in info.json or modality.json)")
        short = video_key or next(iter(videos))
        self.video_key = videos.get(short, {"original_key": short}).get("original_key", short)
        slices = self._action_slices(root, modality, arms)
        lang = modality.get("annotation", {}).get("human.action.task_description", {})
        lang_column = lang.get("original_key", "annotation.human.action.task_description")
        self.fps, self._gripper = float(info["fps"]), gripper_range
        episodes, actions = [], []
        for row in self._json(root / "meta" / "episodes.jsonl")[:max_episodes]:
            e = int(row["episode_index"])
            chunk = e // int(info.get("chunks_size", 1000))
            parquet = root / info["data_path"].format(episode_chunk=chunk, episode_index=e)
            try:
                table = pq.read_table(parquet)
            except (OSError, ValueError) as err:
                raise DataError(f"{parquet}: unreadable parquet ({str(err).splitlines()[0]})") from None
            a = self._actions(parquet, table, slices)
            if "timestamp" not in table.column_names:
                raise DataError(f"{parquet}: no column 'timestamp' (expected one per row, to find its frame)")
            column = lang_column if lang_column in table.column_names else "task_index"
            task_ids = table.column(column).to_numpy() if column in table.column_names else None
            text = self._instruction(root, tasks, task_ids, row)
            video = root / info["video_path"].format(episode_chunk=chunk, video_key=self.video_key, episode_index=e)
            times = table.column("timestamp").to_numpy().astype(np.float64)
            episodes.append(Episode(str(video), str(e), self.name, text, np.arange(len(a)), times))
            actions.append(a)
        if not episodes:
            raise DataError(f"{root}/meta/episodes.jsonl: no episodes")
        self._index(episodes, actions)

    @staticmethod
    def _instruction(root: Path, tasks: dict, task_ids, row: dict) -> str:
        """The episode's text: its first row's task index into tasks.jsonl, else episodes.jsonl's 'tasks'."""
        if task_ids is None:
            return (row.get("tasks") or [""])[0]
        if int(task_ids[0]) not in tasks:
            raise DataError(f"{root}/meta/tasks.jsonl: no task_index {int(task_ids[0])} "
                            f"(episode {row['episode_index']} refers to it)")
        return tasks[int(task_ids[0])]

    @staticmethod
    def _json(path: Path):  # meta/*.json or *.jsonl -> its object or rows
        if not path.is_file():
            raise DataError(f"{path.parent.parent}: missing meta/{path.name} (expected a LeRobot v2.0 dataset)")
        return (loading.read_jsonl if path.suffix == ".jsonl" else loading.read_json)(path, DataError)

    @staticmethod
    def _action_slices(root: Path, modality: dict, arms) -> list:  # -> [(column, start, end)] per arm entry
        table = modality.get("action", {})
        if not table:  # plain LeRobot: the whole action column, already [pos, rot, grip] per arm
            return None
        if arms is None:
            arms = next((v for v in GR00T_ARMS.values() if all(k in table for arm in v for k in arm)), None)
            if arms is None:
                raise DataError(f"{root}/meta/modality.json: action keys {sorted(table)}, expected "
                                f"{' or '.join(str([k for a in v for k in a]) for v in GR00T_ARMS.values())}")
        out = []
        for arm in arms:
            for key, width in zip(arm, ARM_SLICE_WIDTHS):
                if key not in table:
                    raise DataError(f"{root}/meta/modality.json: no action key {key!r}")
                s = table[key]
                if s["end"] - s["start"] != width:
                    raise DataError(f"{root}/meta/modality.json: action.{key} is {s['end'] - s['start']} wide, "
                                    f"expected {width}")
                out.append((s.get("original_key", "action"), s["start"], s["end"]))
        return out

    def _actions(self, parquet: Path, table, slices) -> np.ndarray:  # -> (T, A) model convention
        columns = {}
        for column in {s[0] for s in slices} if slices else {"action"}:
            if column not in table.column_names:
                raise DataError(f"{parquet}: no column {column!r}")
            flat = table.column(column).combine_chunks()
            columns[column] = flat.flatten().to_numpy().reshape(len(table), -1).astype(np.float64)
        raw = np.concatenate([columns[c][:, s:e] for c, s, e in slices], 1) if slices else columns["action"]
        if raw.shape[1] not in GRIPPER_DIMS:
            raise DataError(f"{parquet}: actions are {raw.shape[1]} wide, expected 7 or 14 (one or two arms)")
        if not np.all(np.isfinite(raw)):
            raise DataError(f"{parquet}: action has NaN or infinite values, expected finite")
        opened, closed = self._gripper
        for d in GRIPPER_DIMS[raw.shape[1]]:
            raw[:, d] = 2 * (raw[:, d] - opened) / (closed - opened) - 1  # -> LIBERO's -1 open / +1 close
        return gripper_to_model(raw)

    def _frames(self, episode: Episode, frames: np.ndarray) -> list:
        """Decode from the keyframe before the first wanted timestamp; match frames within half a period."""
        import av

        wanted = episode.times[frames]  # (n,) seconds, increasing
        tolerance, out = 0.5 / self.fps, []
        try:
            with av.open(episode.source) as container:
                stream = container.streams.video[0]
                container.seek(int(wanted[0] / stream.time_base), stream=stream, backward=True, any_frame=False)
                for frame in container.decode(stream):  # earlier frames are skipped; a matching one taken
                    while len(out) < len(wanted) and abs(frame.time - wanted[len(out)]) <= tolerance:
                        out.append(frame.to_ndarray(format="rgb24"))
                    if len(out) == len(wanted) or frame.time > wanted[len(out)] + tolerance:
                        break
        except (OSError, av.error.FFmpegError) as e:
            raise DataError(f"{episode.source}: unreadable video ({str(e).splitlines()[0]})") from None
        if len(out) < len(wanted):
            raise DataError(f"{episode.source}: no frame at t = {wanted[len(out)]:.3f} s (expected one per row)")
        return out


# ----------------------------------------------------------------------------------------------------
# 5. Banks (paper sec. 3.2.2): target/context split, TargetBank, ContextBank

# Context actions are padded to MAR's action width, the widest action (bimanual), with a mask (docs/design.md, "The
# context memory"): anp.Y_WIDTH, imported above


class DatasetView:
    """Some episodes of a dataset (a target or context set). Statistics stay the whole dataset's, so the
    target and context sets of a suite normalise alike."""

    def __init__(self, dataset: EpisodeDataset, episodes):
        self.dataset, self.name, self.action_dim = dataset, dataset.name, dataset.action_dim
        self.episode_ids = np.asarray(sorted(episodes), dtype=int)
        self.indices = np.flatnonzero(np.isin(dataset.episode_of, self.episode_ids))  # (n,) into the dataset

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> Sample:
        return self.dataset[int(self.indices[i])]

    def load(self, positions) -> tuple:
        return self.dataset.load(self.indices[np.asarray(positions, dtype=int)])

    def statistics(self) -> dict:
        return self.dataset.statistics()

    def demos(self) -> set:
        return {(self.dataset.episodes[e].source, self.dataset.episodes[e].key) for e in self.episode_ids}


def check_disjoint(a: DatasetView, b: DatasetView) -> None:
    """No demonstration in both sets (the paper's 'non-overlapped context sets and target sets')."""
    both = a.demos() & b.demos()
    if both:
        source, key = sorted(both)[0]
        raise DataError(f"{source}: {key} is in both the {a.name} target and context sets ({len(both)} demos)")


def split_demos(dataset: EpisodeDataset, context_fraction: float, seed: int) -> tuple:
    """(target view, context view): per task, round(fraction * demos) random demos go to the context set."""
    if not 0.0 <= context_fraction <= 1.0:
        raise DataError(f"context_fraction {context_fraction}: expected a fraction in [0, 1]")
    tasks = sorted({e.task for e in dataset.episodes})
    context = []
    for t, task in enumerate(tasks):  # seeded by (seed, task position): the split ignores file order
        ids = [i for i, e in enumerate(dataset.episodes) if e.task == task]
        order = np.random.default_rng([seed, t]).permutation(len(ids))
        context += [ids[i] for i in order[:round(context_fraction * len(ids))]]
    target = sorted(set(range(len(dataset.episodes))) - set(context))
    views = DatasetView(dataset, target), DatasetView(dataset, context)
    check_disjoint(*views)
    return views


@dataclass
class Batch:
    images: np.ndarray  # (B, H, W, 3) uint8, upright
    instructions: list
    actions: np.ndarray  # (B, A_max) float32, normalised with each sample's own dataset statistics, zero-padded
    action_mask: np.ndarray  # (B, A_max) bool, True on the sample's real action dims
    datasets: list  # statistics key of each sample
    tasks: list  # task name of each sample (LIBERO file stem)
    indices: np.ndarray  # (B,) each sample's transition index in its dataset (a view's: in the whole dataset)


def _resize_uint8(images: np.ndarray, shape) -> np.ndarray:  # (n, h, w, 3) -> (n, H, W, 3)
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=tuple(shape), mode="bilinear", antialias=True, align_corners=False)
    return x.round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()


def make_batch(parts: list, width: int) -> Batch:
    """parts: [(dataset or view, positions)] -> one Batch; images of another size are resized to the first's."""
    images, instructions, actions, masks, names, tasks, indices = [], [], [], [], [], [], []
    for ds, positions in parts:
        indices.append(ds.indices[positions] if isinstance(ds, DatasetView) else np.asarray(positions, dtype=int))
        img, text, act, task = ds.load(positions)
        if images and img.shape[1:] != images[0].shape[1:]:
            img = _resize_uint8(img, images[0].shape[1:3])
        y = np.zeros((len(act), width), dtype=np.float32)
        y[:, :act.shape[1]] = normalize_actions(act, ds.statistics())
        m = np.zeros((len(act), width), dtype=bool)
        m[:, :act.shape[1]] = True
        images.append(img)
        instructions.extend(text)
        actions.append(y)
        masks.append(m)
        names.extend([ds.name] * len(act))
        tasks.extend(task)
    return Batch(np.concatenate(images), instructions, np.concatenate(actions), np.concatenate(masks), names, tasks,
                 np.concatenate(indices))


def task_positions(ds) -> dict:
    """{task: positions of its transitions in `ds`} for a dataset or a view of one."""
    episode_of = ds.dataset.episode_of[ds.indices] if isinstance(ds, DatasetView) else ds.episode_of
    episodes = ds.dataset.episodes if isinstance(ds, DatasetView) else ds.episodes
    tasks = np.array([e.task for e in episodes])[episode_of]  # (n,)
    return {t: np.flatnonzero(tasks == t) for t in sorted(set(tasks.tolist()))}


TARGET_SAMPLING = ("frames", "tasks")


class TargetBank:
    """Batches from all target sets at once (or one: the EACH ablation; or with auxiliary tasks: the
    "SFT + aux" baseline).

    sampling "frames": every transition equally likely, a seeded permutation per epoch over their union,
    dealt to ranks round-robin (rank r takes positions r, r + world_size, ...). sampling "tasks": every
    task equally likely, then a frame of it, each batch seeded by (seed, batch, rank): the paper's step
    counts (18.75K steps per suite alone, 7.5K per task in a ten-task mixture) weigh tasks equally, where
    frames would give a short auxiliary task a few percent of a batch."""

    def __init__(self, datasets, batch_size: int, seed: int, rank: int = 0, world_size: int = 1,
                 sampling: str = "frames"):
        self.datasets = list(datasets.values()) if isinstance(datasets, dict) else list(datasets)
        self.sizes = np.array([len(d) for d in self.datasets])
        if not self.datasets or self.sizes.sum() < batch_size * world_size:
            raise DataError(f"TargetBank: {self.sizes.sum()} transitions, expected at least batch_size x "
                            f"world_size = {batch_size * world_size}")
        if sampling not in TARGET_SAMPLING:
            raise DataError(f"TargetBank: sampling {sampling!r}, expected one of {', '.join(TARGET_SAMPLING)}")
        self.batch_size, self.seed, self.rank, self.world_size = batch_size, seed, rank, world_size
        self.sampling = sampling
        self.width = max(d.action_dim for d in self.datasets)
        self.epoch, self.cursor, self._shard = 0, 0, None
        # (dataset index, positions) per task, for sampling "tasks"
        self.tasks = [(k, pos) for k, d in enumerate(self.datasets) for pos in task_positions(d).values()]
        self.batches = 0

    def _positions(self, epoch: int) -> np.ndarray:  # this rank's share of the epoch's permutation
        """Cut to a multiple of world_size, so every rank's share is equally long and the ranks roll over
        to the next epoch together (DistributedSampler's drop_last)."""
        order = np.random.default_rng([self.seed, epoch]).permutation(self.sizes.sum())
        return order[:len(order) - len(order) % self.world_size][self.rank::self.world_size]

    def next_batch(self) -> Batch:
        if self.sampling == "tasks":
            return self._task_batch()
        picked = []
        while len(picked) < self.batch_size:
            if self._shard is None:
                self._shard = self._positions(self.epoch)
            take = self._shard[self.cursor:self.cursor + self.batch_size - len(picked)]
            picked.extend(take)
            self.cursor += len(take)
            if self.cursor >= len(self._shard):
                self.epoch, self.cursor, self._shard = self.epoch + 1, 0, None
        starts = np.concatenate([[0], np.cumsum(self.sizes)])
        which = np.searchsorted(starts, picked, side="right") - 1  # (B,) dataset of each position
        parts = [(self.datasets[k], np.asarray(picked)[which == k] - starts[k]) for k in np.unique(which)]
        return make_batch(parts, self.width)

    def _task_batch(self) -> Batch:
        rng = np.random.default_rng([self.seed, self.batches, self.rank])
        self.batches += 1
        picks: dict = {}  # dataset index -> positions
        for t in rng.integers(len(self.tasks), size=self.batch_size):
            k, positions = self.tasks[t]
            picks.setdefault(k, []).append(positions[rng.integers(len(positions))])
        return make_batch([(self.datasets[k], np.array(p)) for k, p in sorted(picks.items())], self.width)

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "cursor": self.cursor, "batches": self.batches, "seed": self.seed,
                "sizes": self.sizes.tolist(), "sampling": self.sampling}

    def load_state_dict(self, state: dict) -> None:
        theirs = (state["seed"], state["sizes"], state.get("sampling", "frames"))
        if theirs != (self.seed, self.sizes.tolist(), self.sampling):
            raise DataError(f"TargetBank state for seed, sizes, sampling {theirs}, this bank has "
                            f"{(self.seed, self.sizes.tolist(), self.sampling)}")
        self.epoch, self.cursor, self._shard = state["epoch"], state["cursor"], None
        self.batches = state.get("batches", 0)


class ContextBank:
    """The context sets plus auxiliary tasks. Every K steps, `draw` takes b_C samples from EACH context task
    (paper: K = 200, b_C = 32). Draw d is seeded by (seed, d) alone: every rank draws the same samples and
    a resumed run, given its draw count back, draws what it would have."""

    def __init__(self, datasets: dict, b_C: int, K: int, seed: int, y_width: int = Y_WIDTH):
        if K < 1 or b_C < 1:
            raise DataError(f"ContextBank: K = {K}, b_C = {b_C}, expected both >= 1")
        empty = [n for n, d in datasets.items() if len(d) == 0]
        if empty or not datasets:
            raise DataError(f"ContextBank: no samples in context task(s) {empty or '(none given)'}")
        self.datasets, self.b_C, self.K, self.seed, self.y_width = dict(datasets), b_C, K, seed, y_width
        self.draws = 0

    def due(self, step: int) -> bool:
        return step % self.K == 0

    def draw(self) -> Batch:  # -> b_C x len(datasets) samples, grouped by context task in dict order
        rng = np.random.default_rng([self.seed, self.draws])
        parts = [(d, rng.choice(len(d), size=self.b_C, replace=len(d) < self.b_C)) for d in self.datasets.values()]
        self.draws += 1
        return make_batch(parts, self.y_width)

    def state_dict(self) -> dict:
        return {"draws": self.draws, "seed": self.seed, "b_C": self.b_C, "tasks": list(self.datasets)}

    def load_state_dict(self, state: dict) -> None:
        mine = {"seed": self.seed, "b_C": self.b_C, "tasks": list(self.datasets)}
        theirs = {k: state[k] for k in mine}
        if theirs != mine:
            raise DataError(f"ContextBank state is for {theirs}, this bank is {mine}")
        self.draws = int(state["draws"])


# ----------------------------------------------------------------------------------------------------
# Command line


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--make-toy", metavar="DIR", help="write toy demos (LIBERO HDF5) under DIR")
    p.add_argument("--demos-per-task", type=int, default=toy_world.TOY_DEMOS_PER_TASK,
                   help=f"demos per toy task (default {toy_world.TOY_DEMOS_PER_TASK}; LIBERO has 50)")
    p.add_argument("--no-aux", action="store_true", help="skip the auxiliary tasks")
    p.add_argument("--stats", nargs="+", metavar="DIR", help="print dataset statistics (JSON) of LIBERO suites")
    p.add_argument("--filter-noops", action="store_true", help="with --stats: drop no-op actions first")
    args = p.parse_args(argv)
    if not (args.make_toy or args.stats):
        p.error("nothing to do: give --make-toy DIR or --stats DIR")
    if args.demos_per_task < 1:
        p.error(f"--demos-per-task {args.demos_per_task}: expected >= 1")
    try:
        if args.make_toy:
            make_toy_demos(args.make_toy, args.demos_per_task, aux=not args.no_aux)
        if args.stats:
            print(json.dumps(dataset_statistics(LiberoSuite(d, filter_noops=args.filter_noops) for d in args.stats),
                             indent=2))
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
