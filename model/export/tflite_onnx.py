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


def convert(tflite_path: Path, onnx_path: Path, opset: int = 17, keep_fp16: bool = True) -> dict:
    """Convert; returns {"inputs": {name: NHWC shape}, "outputs": {...}, "ops": {op: count}}."""
    import onnx
    import tflite
    from onnx import TensorProto, helper, numpy_helper

    buf = Path(tflite_path).read_bytes()
    model = tflite.Model.GetRootAsModel(buf, 0)
    if model.SubgraphsLength() != 1:
        raise ConversionError(f"{tflite_path}: {model.SubgraphsLength()} subgraphs, expected 1")
    g = model.Subgraphs(0)
    names = _builtin_names()

    def tname(i: int) -> str:
        return f"t{i}_" + g.Tensors(i).Name().decode().replace("/", "_").replace(";", "_")[:60]

    def shape(i: int) -> list[int]:
        return [int(s) for s in g.Tensors(i).ShapeAsNumpy()] if g.Tensors(i).ShapeLength() else []

    def raw_const(i: int):
        t = g.Tensors(i)
        b = model.Buffers(t.Buffer())
        if b is None or b.DataLength() == 0:
            return None
        dt = _NP_TYPES.get(t.Type())
        if dt is None:
            raise ConversionError(f"tensor {t.Name()!r}: type {t.Type()} not handled")
        a = np.frombuffer(b.DataAsNumpy().tobytes(), dt)
        if t.Sparsity() is not None:
            return ("sparse", a, t.Sparsity())
        return a.reshape(shape(i)) if shape(i) else a

    consts: dict[int, np.ndarray] = {}
    for i in range(g.TensorsLength()):
        c = raw_const(i)
        if c is not None and not (isinstance(c, tuple)):
            consts[i] = c
        elif isinstance(c, tuple):
            consts[i] = densify(c[1], shape(i), c[2])

    nodes, inits, counts = [], {}, {}
    layout = {}  # tensor index -> "nchw" for 4D activations kept channels-first
    value_of = {}  # tensor index -> ONNX value name

    def const_name(arr: np.ndarray, name: str, fp16_ok: bool = True) -> str:
        if name in inits:
            return name
        arr = np.ascontiguousarray(arr)
        if arr.dtype == np.float32 and keep_fp16 and fp16_ok and arr.size > 64 and np.array_equal(
                arr.astype(np.float16).astype(np.float32), arr):
            inits[name + "_fp16"] = numpy_helper.from_array(arr.astype(np.float16), name + "_fp16")
            nodes.append(helper.make_node("Cast", [name + "_fp16"], [name], to=TensorProto.FLOAT))
            inits[name] = None  # marks it produced
        else:
            inits[name] = numpy_helper.from_array(arr, name)
        return name

    def act(out_name: str, fused: int, pre: str) -> str:
        if fused == 0:
            return pre
        if fused == 1:
            nodes.append(helper.make_node("Relu", [pre], [out_name]))
        elif fused == 3:
            nodes.append(helper.make_node("Clip", [pre, const_name(np.array(0, np.float32), "c_zero"),
                                                   const_name(np.array(6, np.float32), "c_six")], [out_name]))
        elif fused == 2:
            nodes.append(helper.make_node("Clip", [pre, const_name(np.array(-1, np.float32), "c_m1"),
                                                   const_name(np.array(1, np.float32), "c_p1")], [out_name]))
        elif fused == 4:
            nodes.append(helper.make_node("Tanh", [pre], [out_name]))
        else:
            raise ConversionError(f"fused activation {fused} not handled")
        return out_name

    def val(i: int) -> str:
        if i in value_of:
            return value_of[i]
        if i in consts:
            return const_name(consts[i], tname(i))
        raise ConversionError(f"tensor {tname(i)} is used before it is produced")

    graph_inputs = []
    for k in range(g.InputsLength()):
        i = g.Inputs(k)
        s = shape(i)
        graph_inputs.append(helper.make_tensor_value_info("input", TensorProto.FLOAT, s))
        if len(s) == 4:
            nodes.append(helper.make_node("Transpose", ["input"], ["input_nchw"], perm=[0, 3, 1, 2]))
            value_of[i], layout[i] = "input_nchw", "nchw"
        else:
            value_of[i] = "input"

    def opts(op, cls):
        o = cls()
        t = op.BuiltinOptions()
        o.Init(t.Bytes, t.Pos)
        return o

    for n in range(g.OperatorsLength()):
        op = g.Operators(n)
        code = model.OperatorCodes(op.OpcodeIndex())
        name = names.get(max(code.BuiltinCode(), code.DeprecatedBuiltinCode()), "?")
        counts[name] = counts.get(name, 0) + 1
        ins = [int(i) for i in op.InputsAsNumpy()]
        outs = [int(i) for i in op.OutputsAsNumpy()]
        o = outs[0]
        out_name = tname(o)
        if name in ("DEQUANTIZE", "DENSIFY"):
            if ins[0] not in consts:
                raise ConversionError(f"{name} of a non-constant tensor {tname(ins[0])} is not handled")
            consts[o] = consts[ins[0]].astype(np.float32) if name == "DEQUANTIZE" else consts[ins[0]]
            continue
        if name in ("CONV_2D", "DEPTHWISE_CONV_2D"):
            x, w = ins[0], ins[1]
            wt = consts[w].astype(np.float32)
            in_shape = shape(x)  # NHWC
            if name == "CONV_2D":
                oo = opts(op, tflite.Conv2DOptions)
                weight = wt.transpose(0, 3, 1, 2)  # OHWI -> OIHW
                group = 1
            else:
                oo = opts(op, tflite.DepthwiseConv2DOptions)
                weight = wt.transpose(3, 0, 1, 2)  # 1HW(C*m) -> (C*m)1HW
                group = in_shape[3]
            kh, kw = weight.shape[2:]
            sh, sw = oo.StrideH(), oo.StrideW()
            dh, dw = oo.DilationHFactor(), oo.DilationWFactor()
            if oo.Padding() == 0:
                pt, pb = _same_pads(in_shape[1], kh, sh, dh)
                pl, pr = _same_pads(in_shape[2], kw, sw, dw)
            else:
                pt = pb = pl = pr = 0
            args = [val(x), const_name(weight, tname(w) + "_oihw")]
            if len(ins) > 2 and ins[2] >= 0:
                args.append(const_name(consts[ins[2]].astype(np.float32), tname(ins[2])))
            pre = out_name + "_pre" if oo.FusedActivationFunction() else out_name
            nodes.append(helper.make_node("Conv", args, [pre], kernel_shape=[kh, kw], strides=[sh, sw],
                                          dilations=[dh, dw], pads=[pt, pl, pb, pr], group=group))
            value_of[o] = act(out_name, oo.FusedActivationFunction(), pre)
            layout[o] = "nchw"
        elif name == "ADD":
            oo = opts(op, tflite.AddOptions)
            a, b = ins
            for t in (a, b):
                if t in consts and (a in layout or b in layout):
                    c = consts[t]
                    if c.ndim == 4:
                        consts[t] = c.transpose(0, 3, 1, 2)
                    elif c.ndim == 1 and c.size > 1:  # per-channel, broadcast over NHWC's last axis
                        consts[t] = c.reshape(1, -1, 1, 1)
            pre = out_name + "_pre" if oo.FusedActivationFunction() else out_name
            nodes.append(helper.make_node("Add", [val(a), val(b)], [pre]))
            value_of[o] = act(out_name, oo.FusedActivationFunction(), pre)
            if a in layout or b in layout:
                layout[o] = "nchw"
        elif name == "PAD":
            p = consts[ins[1]].astype(np.int64)  # [rank, 2] in NHWC
            if ins[0] in layout:
                p = p[[0, 3, 1, 2]]
            pads = np.concatenate([p[:, 0], p[:, 1]])
            nodes.append(helper.make_node("Pad", [val(ins[0]), const_name(pads, out_name + "_pads")], [out_name],
                                          mode="constant"))
            value_of[o] = out_name
            if ins[0] in layout:
                layout[o] = "nchw"
        elif name == "RESIZE_BILINEAR":
            oo = opts(op, tflite.ResizeBilinearOptions)
            size = consts[ins[1]].astype(np.int64)
            s_in = shape(ins[0])
            sizes = np.array([s_in[0], s_in[3], size[0], size[1]], np.int64)
            mode = "align_corners" if oo.AlignCorners() else ("half_pixel" if oo.HalfPixelCenters() else "asymmetric")
            nodes.append(helper.make_node("Resize", [val(ins[0]), "", "", const_name(sizes, out_name + "_sizes")],
                                          [out_name], mode="linear", coordinate_transformation_mode=mode))
            value_of[o], layout[o] = out_name, "nchw"
        elif name == "DEPTH_TO_SPACE":
            oo = opts(op, tflite.DepthToSpaceOptions)
            nodes.append(helper.make_node("DepthToSpace", [val(ins[0])], [out_name], blocksize=oo.BlockSize(),
                                          mode="DCR"))
            value_of[o], layout[o] = out_name, "nchw"
        elif name == "MAX_POOL_2D":
            oo = opts(op, tflite.Pool2DOptions)
            s_in = shape(ins[0])
            kh, kw, sh, sw = oo.FilterHeight(), oo.FilterWidth(), oo.StrideH(), oo.StrideW()
            if oo.Padding() == 0:
                pt, pb = _same_pads(s_in[1], kh, sh)
                pl, pr = _same_pads(s_in[2], kw, sw)
            else:
                pt = pb = pl = pr = 0
            pre = out_name + "_pre" if oo.FusedActivationFunction() else out_name
            nodes.append(helper.make_node("MaxPool", [val(ins[0])], [pre], kernel_shape=[kh, kw], strides=[sh, sw],
                                          pads=[pt, pl, pb, pr]))
            value_of[o] = act(out_name, oo.FusedActivationFunction(), pre)
            layout[o] = "nchw"
        elif name == "RESHAPE":
            src = val(ins[0])
            if ins[0] in layout:
                nodes.append(helper.make_node("Transpose", [src], [out_name + "_nhwc"], perm=[0, 2, 3, 1]))
                src = out_name + "_nhwc"
            target = np.array(shape(o), np.int64)
            nodes.append(helper.make_node("Reshape", [src, const_name(target, out_name + "_shape")], [out_name]))
            value_of[o] = out_name
            if len(target) == 4:
                nodes.append(helper.make_node("Transpose", [out_name], [out_name + "_nchw"], perm=[0, 3, 1, 2]))
                value_of[o], layout[o] = out_name + "_nchw", "nchw"
        elif name == "CONCATENATION":
            oo = opts(op, tflite.ConcatenationOptions)
            axis = oo.Axis()
            rank = len(shape(o))
            axis = axis % rank
            if all(i in layout for i in ins):
                axis = [0, 2, 3, 1][axis]
            elif any(i in layout for i in ins):
                raise ConversionError("CONCATENATION of mixed layouts is not handled")
            pre = out_name + "_pre" if oo.FusedActivationFunction() else out_name
            nodes.append(helper.make_node("Concat", [val(i) for i in ins], [pre], axis=axis))
            value_of[o] = act(out_name, oo.FusedActivationFunction(), pre)
            if all(i in layout for i in ins):
                layout[o] = "nchw"
        elif name == "LOGISTIC":
            nodes.append(helper.make_node("Sigmoid", [val(ins[0])], [out_name]))
            value_of[o] = out_name
            if ins[0] in layout:
                layout[o] = "nchw"
        else:
            raise ConversionError(f"{tflite_path}: operator {name} is not handled by this converter")

    graph_outputs, out_spec = [], {}
    for k in range(g.OutputsLength()):
        i = g.Outputs(k)
        s = shape(i)
        oname = f"output_{k}"
        if i in layout:
            nodes.append(helper.make_node("Transpose", [value_of[i]], [oname], perm=[0, 2, 3, 1]))
        else:
            nodes.append(helper.make_node("Identity", [value_of[i]], [oname]))
        graph_outputs.append(helper.make_tensor_value_info(oname, TensorProto.FLOAT, s))
        out_spec[oname] = {"tflite_name": g.Tensors(i).Name().decode(), "shape": s}
    graph = helper.make_graph(nodes, Path(tflite_path).stem, graph_inputs, graph_outputs,
                              [t for t in inits.values() if t is not None])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)],
                          producer_name="hoitg.model.export.tflite_onnx")
    m.ir_version = 8
    onnx.checker.check_model(m)
    onnx.save(m, str(onnx_path))
    return {"inputs": {"input": shape(g.Inputs(0))}, "outputs": out_spec, "ops": counts}
