#!/usr/bin/env python3
"""Generates the tiny ONNX test models of `wheat3dgs::perceive` (tests/detect.rs, src/perceive).

Every model has the exact input/output signature of the real export it stands in for, and its
outputs are a simple deterministic function of its inputs, so decoded results can be computed by
hand in the tests. The graphs use only standard ONNX operators (opset 17) and no weights beyond a
few constants; each file is a few kilobytes.

Usage: python3 tests/models/make_tiny_models.py [OUT_DIR]   (default: the folder of this script)
       python3 tests/models/make_tiny_models.py --check      (exit 1 if a checked-in file differs)

Needs the `onnx` Python package (the version .ci/test pins: protobuf output is byte-stable for one
version).

Models
------
yolo_tiny.onnx       YOLOv5 export layout, one class: input `images` [1,3,64,64] (RGB 0..1),
                     output `output` [1,64,6]. The image is split into an 8x8 grid of 8x8-pixel
                     cells (row-major, n = row * 8 + col); row n is
                     [cx, cy, w, h, obj, cls] = [col*8+4, row*8+4, 8+16*B, 8+16*B, R, G]
                     where R, G, B are the cell's mean channel values.
yolo_tiny_2cls.onnx  the same with two classes: [cx, cy, 8+16*B, 8+16*B, R, G, B] ([1,64,7]).
yolo_bad_output.onnx input `images` [1,3,64,64], output `output` = the input ([1,3,64,64]): a
                     model whose output does not have the detector layout.
sam_tiny_encoder.onnx  SAM image encoder layout: input `image` [1,3,1024,1024] (normalised),
                     output `image_embeddings` [1,256,64,64]: channels 0..2 are the 16x16 mean of
                     the input's channels, channels 3..255 are zero.
sam_tiny_decoder.onnx  official SAM ONNX decoder layout (segment-anything's export_onnx_model.py):
                     inputs image_embeddings [1,256,64,64], point_coords [1,N,2],
                     point_labels [1,N], mask_input [1,1,256,256], has_mask_input [1],
                     orig_im_size [2]; outputs masks [1,1,H,W], iou_predictions [1,1],
                     low_res_masks [1,1,256,256]. Points 0 and 1 are read as the box corners
                     (x0, y0), (x1, y1) in the 1024 frame. The logit of original pixel (x, y) is
                     min(X - x0, x1 - X, Y - y0, y1 - Y) at its centre mapped to the 1024 frame
                     (X = (x + 0.5) * neww / W with neww = floor(W * 1024 / max(H, W) + 0.5), same
                     for Y), where embedding channel 0 at that point is > 0, else -1. When the
                     first two labels are not [2, 3] every logit is -1 and iou_predictions is 0
                     (1 otherwise). low_res_masks is the box distance on the 256 grid.
"""

import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 17
IR_VERSION = 8
PRODUCER = "wheat3dgs tests/models/make_tiny_models.py"


def const(name, array):
    return helper.make_node("Constant", [], [name], value=numpy_helper.from_array(np.asarray(array), name))


def model(nodes, name, inputs, outputs):
    graph = helper.make_graph(nodes, name, inputs, outputs)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name=PRODUCER)
    m.ir_version = IR_VERSION
    onnx.checker.check_model(m, full_check=True)
    return m


def f32(name, shape):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)


def yolo(classes):
    """YOLO-shaped detector on a 64x64 input with an 8x8 grid of cells."""
    cells = np.array([[c * 8 + 4, r * 8 + 4] for r in range(8) for c in range(8)], dtype=np.float32)
    n = [
        const("cxcy", cells.reshape(1, 64, 2)),
        helper.make_node("AveragePool", ["images"], ["pooled"], kernel_shape=[8, 8], strides=[8, 8]),
        const("shape_flat", np.array([1, 3, 64], dtype=np.int64)),
        helper.make_node("Reshape", ["pooled", "shape_flat"], ["flat"]),
        helper.make_node("Transpose", ["flat"], ["rgb"], perm=[0, 2, 1]),
        const("split_sizes", np.array([1, 1, 1], dtype=np.int64)),
        helper.make_node("Split", ["rgb", "split_sizes"], ["r", "g", "b"], axis=2),
        const("sixteen", np.array(16.0, dtype=np.float32)),
        const("eight", np.array(8.0, dtype=np.float32)),
        helper.make_node("Mul", ["b", "sixteen"], ["b16"]),
        helper.make_node("Add", ["b16", "eight"], ["wh"]),
    ]
    cols = ["cxcy", "wh", "wh", "r", "g"] + (["b"] if classes == 2 else [])
    n.append(helper.make_node("Concat", cols, ["output"], axis=2))
    return model(n, f"yolo_tiny_{classes}cls", [f32("images", [1, 3, 64, 64])], [f32("output", [1, 64, 5 + classes])])


def yolo_bad_output():
    n = [helper.make_node("Identity", ["images"], ["output"])]
    return model(n, "yolo_bad_output", [f32("images", [1, 3, 64, 64])], [f32("output", [1, 3, 64, 64])])


def sam_encoder():
    n = [
        helper.make_node("AveragePool", ["image"], ["pooled"], kernel_shape=[16, 16], strides=[16, 16]),
        const("pads", np.array([0, 0, 0, 0, 0, 253, 0, 0], dtype=np.int64)),
        helper.make_node("Pad", ["pooled", "pads"], ["image_embeddings"], mode="constant"),
    ]
    return model(n, "sam_tiny_encoder", [f32("image", [1, 3, 1024, 1024])], [f32("image_embeddings", [1, 256, 64, 64])])


def sam_decoder():
    f = lambda v: np.array(v, dtype=np.float32)  # noqa: E731
    i64 = lambda v: np.array(v, dtype=np.int64)  # noqa: E731
    n = [
        const("c0", f(0.0)), const("c1", f(1.0)), const("c_half", f(0.5)), const("c_m1", f(-1.0)),
        const("c1024", f(1024.0)), const("c16", f(16.0)), const("c63", f(63.0)), const("c_zero", f(0.0)),
        const("i0", i64(0)), const("i1", i64(1)), const("i2", i64(2)), const("i3", i64(3)),
        # Image size and the resize of the longest side to 1024.
        helper.make_node("Gather", ["orig_im_size", "i0"], ["H"], axis=0),
        helper.make_node("Gather", ["orig_im_size", "i1"], ["W"], axis=0),
        helper.make_node("Max", ["H", "W"], ["longest"]),
        helper.make_node("Div", ["c1024", "longest"], ["scale"]),
        helper.make_node("Mul", ["H", "scale"], ["Hs"]),
        helper.make_node("Add", ["Hs", "c_half"], ["Hs5"]),
        helper.make_node("Floor", ["Hs5"], ["newh"]),
        helper.make_node("Mul", ["W", "scale"], ["Ws"]),
        helper.make_node("Add", ["Ws", "c_half"], ["Ws5"]),
        helper.make_node("Floor", ["Ws5"], ["neww"]),
        helper.make_node("Div", ["newh", "H"], ["fy"]),
        helper.make_node("Div", ["neww", "W"], ["fx"]),
        # Pixel centres of the original image in the 1024 frame.
        helper.make_node("Range", ["c0", "W", "c1"], ["xr"]),
        helper.make_node("Add", ["xr", "c_half"], ["xc"]),
        helper.make_node("Mul", ["xc", "fx"], ["xs"]),
        helper.make_node("Range", ["c0", "H", "c1"], ["yr"]),
        helper.make_node("Add", ["yr", "c_half"], ["yc"]),
        helper.make_node("Mul", ["yc", "fy"], ["ys"]),
        # Box corners: points 0 and 1.
        const("pc_starts", i64([0, 0, 0])), const("pc_ends", i64([1, 2, 2])),
        helper.make_node("Slice", ["point_coords", "pc_starts", "pc_ends"], ["pc2"]),
        const("shape4", i64([4])),
        helper.make_node("Reshape", ["pc2", "shape4"], ["pc4"]),
        helper.make_node("Gather", ["pc4", "i0"], ["x0"], axis=0),
        helper.make_node("Gather", ["pc4", "i1"], ["y0"], axis=0),
        helper.make_node("Gather", ["pc4", "i2"], ["x1"], axis=0),
        helper.make_node("Gather", ["pc4", "i3"], ["y1"], axis=0),
    ]

    def box_distance(prefix, xs, ys):
        return [
            helper.make_node("Sub", [xs, "x0"], [prefix + "dxa"]),
            helper.make_node("Sub", ["x1", xs], [prefix + "dxb"]),
            helper.make_node("Min", [prefix + "dxa", prefix + "dxb"], [prefix + "dx"]),
            helper.make_node("Sub", [ys, "y0"], [prefix + "dya"]),
            helper.make_node("Sub", ["y1", ys], [prefix + "dyb"]),
            helper.make_node("Min", [prefix + "dya", prefix + "dyb"], [prefix + "dy"]),
            helper.make_node("Unsqueeze", [prefix + "dy", "ax1"], [prefix + "dy2"]),
            helper.make_node("Unsqueeze", [prefix + "dx", "ax0"], [prefix + "dx2"]),
            helper.make_node("Min", [prefix + "dy2", prefix + "dx2"], [prefix + "d"]),
        ]

    n += [const("ax0", i64([0])), const("ax1", i64([1])), const("ax01", i64([0, 1]))]
    n += box_distance("full_", "xs", "ys")
    n += [
        # Embedding channel 0 at each pixel's cell of the 64x64 grid.
        const("e_starts", i64([0, 0])), const("e_ends", i64([1, 1])), const("e_axes", i64([0, 1])),
        helper.make_node("Slice", ["image_embeddings", "e_starts", "e_ends", "e_axes"], ["e00"]),
        const("shape64", i64([64, 64])),
        helper.make_node("Reshape", ["e00", "shape64"], ["E0"]),
        helper.make_node("Div", ["xs", "c16"], ["xcell"]),
        helper.make_node("Floor", ["xcell"], ["xcf"]),
        helper.make_node("Clip", ["xcf", "c_zero", "c63"], ["xcc"]),
        helper.make_node("Cast", ["xcc"], ["ix"], to=TensorProto.INT64),
        helper.make_node("Div", ["ys", "c16"], ["ycell"]),
        helper.make_node("Floor", ["ycell"], ["ycf"]),
        helper.make_node("Clip", ["ycf", "c_zero", "c63"], ["ycc"]),
        helper.make_node("Cast", ["ycc"], ["iy"], to=TensorProto.INT64),
        helper.make_node("Gather", ["E0", "iy"], ["Erows"], axis=0),
        helper.make_node("Gather", ["Erows", "ix"], ["Epix"], axis=1),
        helper.make_node("Greater", ["Epix", "c0"], ["fg"]),
        helper.make_node("Where", ["fg", "full_d", "c_m1"], ["logits0"]),
        # Labels of the two box points must be [2, 3].
        const("pl_starts", i64([0, 0])), const("pl_ends", i64([1, 2])),
        helper.make_node("Slice", ["point_labels", "pl_starts", "pl_ends"], ["pl2"]),
        const("box_labels", f([[2.0, 3.0]])),
        helper.make_node("Equal", ["pl2", "box_labels"], ["pl_eq"]),
        helper.make_node("Cast", ["pl_eq"], ["pl_eqf"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMin", ["pl_eqf"], ["ok"], keepdims=0),
        helper.make_node("Mul", ["logits0", "ok"], ["logits1"]),
        helper.make_node("Sub", ["ok", "c1"], ["okm1"]),
        helper.make_node("Add", ["logits1", "okm1"], ["logits"]),
        helper.make_node("Unsqueeze", ["logits", "ax01"], ["masks"]),
        # mask_input and has_mask_input take part with weight 0.
        helper.make_node("ReduceSum", ["mask_input"], ["mi_sum"], keepdims=0),
        helper.make_node("Mul", ["mi_sum", "has_mask_input"], ["mi_w"]),
        helper.make_node("Mul", ["mi_w", "c_zero"], ["mi_0"]),
        helper.make_node("Add", ["ok", "mi_0"], ["iou1"]),
        const("shape11", i64([1, 1])),
        helper.make_node("Reshape", ["iou1", "shape11"], ["iou_predictions"]),
        # Low-resolution logits: the box distance on the 256 grid (4 px of the 1024 frame each).
        const("g256", ((np.arange(256, dtype=np.float32) + 0.5) * 4.0)),
    ]
    n += box_distance("low_", "g256", "g256")
    n += [helper.make_node("Unsqueeze", ["low_d", "ax01"], ["low_res_masks"])]
    inputs = [
        f32("image_embeddings", [1, 256, 64, 64]),
        f32("point_coords", [1, "num_points", 2]),
        f32("point_labels", [1, "num_points"]),
        f32("mask_input", [1, 1, 256, 256]),
        f32("has_mask_input", [1]),
        f32("orig_im_size", [2]),
    ]
    outputs = [
        f32("masks", [1, 1, "H", "W"]),
        f32("iou_predictions", [1, 1]),
        f32("low_res_masks", [1, 1, 256, 256]),
    ]
    return model(n, "sam_tiny_decoder", inputs, outputs)


MODELS = {
    "yolo_tiny.onnx": lambda: yolo(1),
    "yolo_tiny_2cls.onnx": lambda: yolo(2),
    "yolo_bad_output.onnx": yolo_bad_output,
    "sam_tiny_encoder.onnx": sam_encoder,
    "sam_tiny_decoder.onnx": sam_decoder,
}


def main(argv):
    here = os.path.dirname(os.path.abspath(__file__))
    check = "--check" in argv
    args = [a for a in argv if a != "--check"]
    out = args[0] if args else here
    os.makedirs(out, exist_ok=True)
    stale = []
    for name, make in MODELS.items():
        data = make().SerializeToString()
        path = os.path.join(out, name)
        if check:
            with open(path, "rb") as fh:
                if fh.read() != data:
                    stale.append(name)
            continue
        with open(path, "wb") as fh:
            fh.write(data)
        print(f"{path}: {len(data)} bytes")
    if stale:
        print("out of date (rerun tests/models/make_tiny_models.py): " + ", ".join(stale), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
