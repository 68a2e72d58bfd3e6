"""A small TFLite -> ONNX converter for the float convolutional graphs of MediaPipe's BlazePose.

Build-time only (``python -m hoitg.model.export.build_person``): the service runs the ONNX files with
onnxruntime and never imports this. It reads the flatbuffer with the ``tflite`` schema package
and covers what those graphs use: CONV_2D, DEPTHWISE_CONV_2D, ADD, PAD, RESIZE_BILINEAR,
DEPTH_TO_SPACE, MAX_POOL_2D, RESHAPE, CONCATENATION, LOGISTIC, with fused activations, and the
weight encodings DEQUANTIZE (fp16 weights) and DENSIFY (sparse weights), which are folded into
constants here. Anything else fails naming the operator.

Layout: TFLite is NHWC, ONNX's Conv is NCHW. Every 4D activation is kept NCHW inside the graph;
the input is transposed once at the start, 4D outputs back at the end, and a RESHAPE of a 4D
activation first returns it to NHWC so that the element order is TFLite's.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

_NP_TYPES = {0: np.float32, 1: np.float16, 2: np.int32, 3: np.uint8, 4: np.int64, 9: np.int8}


class ConversionError(ValueError):
    pass


def _builtin_names():
    import tflite

    return {v: k for k, v in tflite.BuiltinOperator.__dict__.items() if not k.startswith("_")}


def _vector(table, kind: int) -> np.ndarray:
    """A sparsity index array (flatbuffer union: 1 int32, 2 uint16, 3 uint8 vector)."""
    import tflite

    cls = {1: tflite.Int32Vector, 2: tflite.Uint16Vector, 3: tflite.Uint8Vector}[kind]
    v = cls()
    v.Init(table.Bytes, table.Pos)
    return v.ValuesAsNumpy()


def densify(values: np.ndarray, shape, sparsity) -> np.ndarray:
    """TFLite's sparse tensor format (traversal order, block map, DENSE / SPARSE_CSR levels) -> dense."""
    shape = [int(s) for s in shape]
    rank = len(shape)
    order = [int(i) for i in sparsity.TraversalOrderAsNumpy()]
    block_map = [] if sparsity.BlockMapIsNone() else [int(i) for i in sparsity.BlockMapAsNumpy()]
    levels = []
    for i in range(sparsity.DimMetadataLength()):
        d = sparsity.DimMetadata(i)
        if d.Format() == 0:
            levels.append(("dense", int(d.DenseSize())))
        else:
            levels.append(("csr", _vector(d.ArraySegments(), d.ArraySegmentsType()),
                           _vector(d.ArrayIndices(), d.ArrayIndicesType())))
    block_size = {}
    for j, dim in enumerate(block_map):
        lvl = order.index(rank + j)
        block_size[dim] = levels[lvl][1]
    out = np.zeros(shape, values.dtype)
    coord = [0] * len(order)

    def walk(level: int, pos: int):
        if level == len(order):
            idx = [0] * rank
            for lv, dim in enumerate(order):
                if dim < rank:
                    idx[dim] += coord[lv] * block_size.get(dim, 1)
                else:
                    idx[block_map[dim - rank]] += coord[lv]
            out[tuple(idx)] = values[pos]
            return
        spec = levels[level]
        if spec[0] == "dense":
            for k in range(spec[1]):
                coord[level] = k
                walk(level + 1, pos * spec[1] + k)
        else:
            seg, ind = spec[1], spec[2]
            for k in range(int(seg[pos]), int(seg[pos + 1])):
                coord[level] = int(ind[k])
                walk(level + 1, k)

    walk(0, 0)
    return out


def _same_pads(in_size: int, k: int, stride: int, dilation: int = 1) -> tuple[int, int]:
    eff = (k - 1) * dilation + 1
    out = -(-in_size // stride)
    total = max((out - 1) * stride + eff - in_size, 0)
    return total // 2, total - total // 2


class _Graph:
    """The conversion's state: the TFLite subgraph being read and the ONNX graph being written (nodes,
    initialisers, which tensors are kept channels-first, each tensor's ONNX value name)."""

    def __init__(self, model, keep_fp16: bool):
        from onnx import TensorProto, helper, numpy_helper

        self.helper, self.numpy_helper, self.TensorProto = helper, numpy_helper, TensorProto
        self.model, self.g, self.keep_fp16 = model, model.Subgraphs(0), keep_fp16
        self.nodes, self.inits, self.counts = [], {}, {}
        self.layout = {}  # tensor index -> "nchw" for 4D activations kept channels-first
        self.value_of = {}  # tensor index -> ONNX value name
        self.consts: dict[int, np.ndarray] = {}
        for k in range(self.g.TensorsLength()):
            c = self.raw_const(k)
            if isinstance(c, tuple):
                self.consts[k] = densify(c[1], self.shape(k), c[2])
            elif c is not None:
                self.consts[k] = c

    def tname(self, i: int) -> str:
        return f"t{i}_" + self.g.Tensors(i).Name().decode().replace("/", "_").replace(";", "_")[:60]

    def shape(self, i: int) -> list[int]:
        t = self.g.Tensors(i)
        return [int(v) for v in t.ShapeAsNumpy()] if t.ShapeLength() else []

    def raw_const(self, i: int):
        t = self.g.Tensors(i)
        b = self.model.Buffers(t.Buffer())
        if b is None or b.DataLength() == 0:
            return None
        dt = _NP_TYPES.get(t.Type())
        if dt is None:
            raise ConversionError(f"tensor {t.Name()!r}: type {t.Type()} not handled")
        a = np.frombuffer(b.DataAsNumpy().tobytes(), dt)
        if t.Sparsity() is not None:
            return ("sparse", a, t.Sparsity())
        return a.reshape(self.shape(i)) if self.shape(i) else a

    def node(self, op: str, inputs, outputs, **attrs) -> None:
        self.nodes.append(self.helper.make_node(op, inputs, outputs, **attrs))

    def const_name(self, arr: np.ndarray, name: str, fp16_ok: bool = True) -> str:
        """An initialiser (fp16 with a Cast where the values are exactly fp16 and the array is large)."""
        if name in self.inits:
            return name
        arr = np.ascontiguousarray(arr)
        if arr.dtype == np.float32 and self.keep_fp16 and fp16_ok and arr.size > 64 and np.array_equal(
                arr.astype(np.float16).astype(np.float32), arr):
            self.inits[name + "_fp16"] = self.numpy_helper.from_array(arr.astype(np.float16), name + "_fp16")
            self.node("Cast", [name + "_fp16"], [name], to=self.TensorProto.FLOAT)
            self.inits[name] = None  # marks it produced
        else:
            self.inits[name] = self.numpy_helper.from_array(arr, name)
        return name

    def act(self, out_name: str, fused: int, pre: str) -> str:
        """A fused activation applied to ``pre`` -> the value that carries the result."""
        if fused == 0:
            return pre
        if fused == 1:
            self.node("Relu", [pre], [out_name])
        elif fused in (2, 3):  # RELU_N1_TO_1, RELU6
            lo, hi = (-1, 1) if fused == 2 else (0, 6)
            names = ("c_m1", "c_p1") if fused == 2 else ("c_zero", "c_six")
            self.node("Clip", [pre, self.const_name(np.array(lo, np.float32), names[0]),
                               self.const_name(np.array(hi, np.float32), names[1])], [out_name])
        elif fused == 4:
            self.node("Tanh", [pre], [out_name])
        else:
            raise ConversionError(f"fused activation {fused} not handled")
        return out_name

    def fused(self, o: int, out_name: str, fused: int, op: str, inputs, **attrs) -> None:
        """``op`` then its fused activation, the result recorded as tensor ``o``'s value."""
        pre = out_name + "_pre" if fused else out_name
        self.node(op, inputs, [pre], **attrs)
        self.value_of[o] = self.act(out_name, fused, pre)

    def val(self, i: int) -> str:
        if i in self.value_of:
            return self.value_of[i]
        if i in self.consts:
            return self.const_name(self.consts[i], self.tname(i))
        raise ConversionError(f"tensor {self.tname(i)} is used before it is produced")

    def add_inputs(self) -> list:
        out = []
        for k in range(self.g.InputsLength()):
            i = self.g.Inputs(k)
            s = self.shape(i)
            out.append(self.helper.make_tensor_value_info("input", self.TensorProto.FLOAT, s))
            if len(s) == 4:
                self.node("Transpose", ["input"], ["input_nchw"], perm=[0, 3, 1, 2])
                self.value_of[i], self.layout[i] = "input_nchw", "nchw"
            else:
                self.value_of[i] = "input"
        return out

    def add_outputs(self) -> tuple[list, dict]:
        graph_outputs, out_spec = [], {}
        for k in range(self.g.OutputsLength()):
            i = self.g.Outputs(k)
            s = self.shape(i)
            oname = f"output_{k}"
            if i in self.layout:
                self.node("Transpose", [self.value_of[i]], [oname], perm=[0, 2, 3, 1])
            else:
                self.node("Identity", [self.value_of[i]], [oname])
            graph_outputs.append(self.helper.make_tensor_value_info(oname, self.TensorProto.FLOAT, s))
            out_spec[oname] = {"tflite_name": self.g.Tensors(i).Name().decode(), "shape": s}
        return graph_outputs, out_spec


def _options(op, cls):
    o = cls()
    t = op.BuiltinOptions()
    o.Init(t.Bytes, t.Pos)
    return o


def _pool_pads(padding: int, in_hw, k, stride, dilation=(1, 1)) -> list[int]:
    """ONNX pads [top, left, bottom, right] for TFLite's SAME (0) or VALID padding."""
    if padding != 0:
        return [0, 0, 0, 0]
    pt, pb = _same_pads(in_hw[0], k[0], stride[0], dilation[0])
    pl, pr = _same_pads(in_hw[1], k[1], stride[1], dilation[1])
    return [pt, pl, pb, pr]


# ------------------------------------------------------------------ one function per operator
# each: (graph, the TFLite operator, its input tensor indices, its output tensor index, the output's name)
def _op_constant(gr: _Graph, op, ins, o, out_name, name) -> None:
    """DEQUANTIZE (fp16 weights) and DENSIFY (sparse weights): folded into constants."""
    if ins[0] not in gr.consts:
        raise ConversionError(f"{name} of a non-constant tensor {gr.tname(ins[0])} is not handled")
    gr.consts[o] = gr.consts[ins[0]].astype(np.float32) if name == "DEQUANTIZE" else gr.consts[ins[0]]


def _op_conv(gr: _Graph, op, ins, o, out_name, name) -> None:
    import tflite

    x, w = ins[0], ins[1]
    wt = gr.consts[w].astype(np.float32)
    in_shape = gr.shape(x)  # NHWC
    if name == "CONV_2D":
        oo = _options(op, tflite.Conv2DOptions)
        weight, group = wt.transpose(0, 3, 1, 2), 1  # OHWI -> OIHW
    else:
        oo = _options(op, tflite.DepthwiseConv2DOptions)
        weight, group = wt.transpose(3, 0, 1, 2), in_shape[3]  # 1HW(C*m) -> (C*m)1HW
    kh, kw = weight.shape[2:]
    sh, sw = oo.StrideH(), oo.StrideW()
    dh, dw = oo.DilationHFactor(), oo.DilationWFactor()
    pads = _pool_pads(oo.Padding(), in_shape[1:3], (kh, kw), (sh, sw), (dh, dw))
    args = [gr.val(x), gr.const_name(weight, gr.tname(w) + "_oihw")]
    if len(ins) > 2 and ins[2] >= 0:
        args.append(gr.const_name(gr.consts[ins[2]].astype(np.float32), gr.tname(ins[2])))
    gr.fused(o, out_name, oo.FusedActivationFunction(), "Conv", args, kernel_shape=[kh, kw], strides=[sh, sw],
             dilations=[dh, dw], pads=pads, group=group)
    gr.layout[o] = "nchw"


def _op_add(gr: _Graph, op, ins, o, out_name, name) -> None:
    import tflite

    oo = _options(op, tflite.AddOptions)
    a, b = ins
    nchw = a in gr.layout or b in gr.layout
    for t in (a, b):
        if t in gr.consts and nchw:
            c = gr.consts[t]
            if c.ndim == 4:
                gr.consts[t] = c.transpose(0, 3, 1, 2)
            elif c.ndim == 1 and c.size > 1:  # per-channel, broadcast over NHWC's last axis
                gr.consts[t] = c.reshape(1, -1, 1, 1)
    gr.fused(o, out_name, oo.FusedActivationFunction(), "Add", [gr.val(a), gr.val(b)])
    if nchw:
        gr.layout[o] = "nchw"


def _op_pad(gr: _Graph, op, ins, o, out_name, name) -> None:
    p = gr.consts[ins[1]].astype(np.int64)  # [rank, 2] in NHWC
    if ins[0] in gr.layout:
        p = p[[0, 3, 1, 2]]
    pads = np.concatenate([p[:, 0], p[:, 1]])
    gr.node("Pad", [gr.val(ins[0]), gr.const_name(pads, out_name + "_pads")], [out_name], mode="constant")
    gr.value_of[o] = out_name
    if ins[0] in gr.layout:
        gr.layout[o] = "nchw"


def _op_resize_bilinear(gr: _Graph, op, ins, o, out_name, name) -> None:
    import tflite

    oo = _options(op, tflite.ResizeBilinearOptions)
    size = gr.consts[ins[1]].astype(np.int64)
    s_in = gr.shape(ins[0])
    sizes = np.array([s_in[0], s_in[3], size[0], size[1]], np.int64)
    mode = "align_corners" if oo.AlignCorners() else ("half_pixel" if oo.HalfPixelCenters() else "asymmetric")
    gr.node("Resize", [gr.val(ins[0]), "", "", gr.const_name(sizes, out_name + "_sizes")], [out_name],
            mode="linear", coordinate_transformation_mode=mode)
    gr.value_of[o], gr.layout[o] = out_name, "nchw"


def _op_depth_to_space(gr: _Graph, op, ins, o, out_name, name) -> None:
    import tflite

    oo = _options(op, tflite.DepthToSpaceOptions)
    gr.node("DepthToSpace", [gr.val(ins[0])], [out_name], blocksize=oo.BlockSize(), mode="DCR")
    gr.value_of[o], gr.layout[o] = out_name, "nchw"


def _op_max_pool(gr: _Graph, op, ins, o, out_name, name) -> None:
    import tflite

    oo = _options(op, tflite.Pool2DOptions)
    kh, kw, sh, sw = oo.FilterHeight(), oo.FilterWidth(), oo.StrideH(), oo.StrideW()
    pads = _pool_pads(oo.Padding(), gr.shape(ins[0])[1:3], (kh, kw), (sh, sw))
    gr.fused(o, out_name, oo.FusedActivationFunction(), "MaxPool", [gr.val(ins[0])], kernel_shape=[kh, kw],
             strides=[sh, sw], pads=pads)
    gr.layout[o] = "nchw"


def _op_reshape(gr: _Graph, op, ins, o, out_name, name) -> None:
    """A 4D activation back to NHWC first, so that the element order is TFLite's."""
    src = gr.val(ins[0])
    if ins[0] in gr.layout:
        gr.node("Transpose", [src], [out_name + "_nhwc"], perm=[0, 2, 3, 1])
        src = out_name + "_nhwc"
    target = np.array(gr.shape(o), np.int64)
    gr.node("Reshape", [src, gr.const_name(target, out_name + "_shape")], [out_name])
    gr.value_of[o] = out_name
    if len(target) == 4:
        gr.node("Transpose", [out_name], [out_name + "_nchw"], perm=[0, 3, 1, 2])
        gr.value_of[o], gr.layout[o] = out_name + "_nchw", "nchw"


def _op_concatenation(gr: _Graph, op, ins, o, out_name, name) -> None:
    import tflite

    oo = _options(op, tflite.ConcatenationOptions)
    axis = oo.Axis() % len(gr.shape(o))
    nchw = all(i in gr.layout for i in ins)
    if nchw:
        axis = [0, 2, 3, 1][axis]
    elif any(i in gr.layout for i in ins):
        raise ConversionError("CONCATENATION of mixed layouts is not handled")
    gr.fused(o, out_name, oo.FusedActivationFunction(), "Concat", [gr.val(i) for i in ins], axis=axis)
    if nchw:
        gr.layout[o] = "nchw"


def _op_logistic(gr: _Graph, op, ins, o, out_name, name) -> None:
    gr.node("Sigmoid", [gr.val(ins[0])], [out_name])
    gr.value_of[o] = out_name
    if ins[0] in gr.layout:
        gr.layout[o] = "nchw"


OPERATORS = {"DEQUANTIZE": _op_constant, "DENSIFY": _op_constant, "CONV_2D": _op_conv,
             "DEPTHWISE_CONV_2D": _op_conv, "ADD": _op_add, "PAD": _op_pad,
             "RESIZE_BILINEAR": _op_resize_bilinear, "DEPTH_TO_SPACE": _op_depth_to_space,
             "MAX_POOL_2D": _op_max_pool, "RESHAPE": _op_reshape, "CONCATENATION": _op_concatenation,
             "LOGISTIC": _op_logistic}


def convert(tflite_path: Path, onnx_path: Path, opset: int = 17, keep_fp16: bool = True) -> dict:
    """Convert; returns {"inputs": {name: NHWC shape}, "outputs": {...}, "ops": {op: count}}."""
    import onnx
    import tflite

    model = tflite.Model.GetRootAsModel(Path(tflite_path).read_bytes(), 0)
    if model.SubgraphsLength() != 1:
        raise ConversionError(f"{tflite_path}: {model.SubgraphsLength()} subgraphs, expected 1")
    gr = _Graph(model, keep_fp16)
    names = _builtin_names()
    graph_inputs = gr.add_inputs()
    for n in range(gr.g.OperatorsLength()):
        op = gr.g.Operators(n)
        code = model.OperatorCodes(op.OpcodeIndex())
        name = names.get(max(code.BuiltinCode(), code.DeprecatedBuiltinCode()), "?")
        gr.counts[name] = gr.counts.get(name, 0) + 1
        handler = OPERATORS.get(name)
        if handler is None:
            raise ConversionError(f"{tflite_path}: operator {name} is not handled by this converter")
        o = int(op.OutputsAsNumpy()[0])
        handler(gr, op, [int(i) for i in op.InputsAsNumpy()], o, gr.tname(o), name)
    graph_outputs, out_spec = gr.add_outputs()
    graph = gr.helper.make_graph(gr.nodes, Path(tflite_path).stem, graph_inputs, graph_outputs,
                                 [t for t in gr.inits.values() if t is not None])
    m = gr.helper.make_model(graph, opset_imports=[gr.helper.make_opsetid("", opset)],
                             producer_name="hoitg.model.export.tflite_onnx")
    m.ir_version = 8
    onnx.checker.check_model(m)
    onnx.save(m, str(onnx_path))
    return {"inputs": {"input": gr.shape(gr.g.Inputs(0))}, "outputs": out_spec, "ops": gr.counts}
