"""Run a cmsnet-export artefact on one camera frame: numpy + onnxruntime + OpenCV, nothing else.

The code a vehicle integrator copies. Everything it needs to feed the network and read its output
comes from the artefact's own metadata (the ``cmsnet.*`` entries of its ONNX metadata_props):
input layout, dtype and normalisation, output kind, class names and colours.

    python deploy_onnxruntime.py model.int8.onnx frame.jpg labels.png
"""

from __future__ import annotations

import json
import sys

import cv2
import numpy as np
import onnxruntime as ort


def read_metadata(session: ort.InferenceSession) -> dict:
    """The artefact's cmsnet.* metadata entries, each a JSON value."""
    props = session.get_modelmeta().custom_metadata_map
    meta = {k[len("cmsnet.") :]: json.loads(v) for k, v in props.items() if k.startswith("cmsnet.")}
    if not meta:
        raise SystemExit("this ONNX file carries no cmsnet-export metadata")
    return meta


def preprocess(frame_rgb: np.ndarray, spec: dict) -> np.ndarray:
    """An H×W×3 uint8 RGB camera frame → the network's input tensor (batch of one)."""
    h, w = spec["height"], spec["width"]
    if frame_rgb.shape[:2] != (h, w):
        shrinking = h <= frame_rgb.shape[0] and w <= frame_rgb.shape[1]
        interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
        frame_rgb = cv2.resize(frame_rgb, (w, h), interpolation=interpolation)
    x = frame_rgb[None]
    if spec["normalisation"] == "x / 127.5 - 1":
        x = x.astype(np.float32) / 127.5 - 1.0
    if spec["layout"] == "NCHW":
        x = x.transpose(0, 3, 1, 2)
    return np.ascontiguousarray(x, dtype=spec["dtype"])


def to_labels(output: np.ndarray, spec: dict, size: tuple[int, int]) -> np.ndarray:
    """The first output → an H×W label map at the input size (argmax of scores if needed)."""
    if spec["kind"] != "labels":
        output = output.argmax(axis=1)
    labels = output[0].astype(np.uint8)
    if labels.shape != size:  # low-resolution output (final_upsample: low_res)
        labels = cv2.resize(labels, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
    return labels


def main(model: str, image: str, out: str) -> None:
    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    meta = read_metadata(session)
    bgr = cv2.imread(image, cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"{image}: cannot be read as an image")
    x = preprocess(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), meta["input"])
    output = session.run(None, {meta["input"]["name"]: x})[0]
    labels = to_labels(output, meta["output"], (meta["input"]["height"], meta["input"]["width"]))
    palette = np.array([c["colour"] for c in meta["classes"]], dtype=np.uint8)
    cv2.imwrite(out, cv2.cvtColor(palette[labels], cv2.COLOR_RGB2BGR))
    shares = np.bincount(labels.ravel(), minlength=len(palette)) / labels.size
    for c, share in zip(meta["classes"], shares, strict=True):
        if share:
            print(f"{c['name']}: {100 * share:.1f} %")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit(__doc__)
    main(*sys.argv[1:])
