"""OpenVINO with bf16 where the answer allows it: the bundle's graph run as six segments.

Measured on the default bundle (docs/BENCHMARKS.md, "Session 7"): bf16 everywhere moves the
human vertices ~4-6 mm from fp32; the deviation comes from the layers that turn features into
metre-scale numbers or crop placements (the hand boxes found from the body's heatmaps, the init
stage's rotation, shape and camera heads, whose 6D rotations drive the body model; the encoder's
first linear, which reads the tokens' coordinates, and its last one, which writes the
corrections), not from the convolutions or the encoder's attention. So (:data:`PLAN`):

1. ``body_backbone`` (bf16): the body's ResNet;
2. ``hand_boxes`` (f32): the body's heatmaps, the box net, the hand crops' grid sampling;
3. ``hand_backbone`` (bf16): the hands' ResNet;
4. ``heads`` (f32): the hand, body and object heads, the body model, the token sampling and the
   encoder's first linear;
5. ``encoder`` (bf16): the TG encoder's transformer layers and graph blocks;
6. ``tail`` (f32): the encoder's last linear, the residual sums, the up-sampling, Procrustes.

Each segment is a sub-graph of the bundle's own ONNX file cut at tensors found by the network's
module names (``init_stage.body_position_net``, ``init_stage.hand_position_net``,
``tgformer.trans_linear*``: the reference's names, kept by the export and the official import
alike), compiled by OpenVINO's CPU plugin with its own precision hint; the tensors between them
pass in OpenVINO's shared memory. A graph without those names cannot be split and the engine says
so (``auto`` then skips it with the reason). Needs ``onnx`` and ``openvino`` (the ``openvino`` extra).
"""
from __future__ import annotations

import re
import threading
from dataclasses import dataclass, field

import numpy as np

BACKBONE = "/net/init_stage/backbone/"
BODY_HEAD = "/net/init_stage/body_position_net/"
HAND_HEAD = "/net/init_stage/hand_position_net/"
ENCODER = "/net/tgformer/"
PLAN = (("body_backbone", "bf16"), ("hand_boxes", "f32"), ("hand_backbone", "bf16"), ("heads", "f32"),
        ("encoder", "bf16"), ("tail", "f32"))


@dataclass
class Segment:
    name: str
    precision: str
    proto: object  # onnx.ModelProto (None once compiled)
    inputs: list = field(default_factory=list)
    outputs: list = field(default_factory=list)
    nodes: int = 0


def reads(node) -> list[str]:
    """The tensors a node reads: its inputs and, for If/Loop/Scan, the outer names its subgraphs use."""
    out = list(node.input)
    for a in node.attribute:
        for sub in ([a.g] if a.HasField("g") else []) + list(a.graphs):
            made = {o for n in sub.node for o in n.output} | {i.name for i in sub.input} | \
                   {t.name for t in sub.initializer}
            out.extend(t for n in sub.node for t in reads(n) if t and t not in made)
    return out


def _static_nodes(graph) -> set:
    """Indices of the nodes computed from weights alone (Constant, the fp16 weights' Casts)."""
    known = {t.name for t in graph.initializer}
    out = set()
    for i, n in enumerate(graph.node):
        if all(not t or t in known for t in reads(n)):
            out.add(i)
            known.update(n.output)
    return out


def _producers(graph) -> dict:
    """Tensor name -> the index of the node that makes it."""
    return {o: i for i, n in enumerate(graph.node) for o in n.output}


def _weights(graph, static) -> set:
    """The tensors that hold weights: initializers and what weight-only nodes make of them."""
    return {t.name for t in graph.initializer} | {o for i in static for o in graph.node[i].output}


def _region(graph, static, prefix: str) -> tuple[set, set]:
    """(inputs, outputs) of the non-static nodes whose names start with ``prefix``: tensors they
    read that others make (weights excluded), tensors they make that others (or the graph) read."""
    inside = {i for i, n in enumerate(graph.node) if n.name.startswith(prefix) and i not in static}
    if not inside:
        return set(), set()
    made = {o for i in inside for o in graph.node[i].output}
    weights = _weights(graph, static)
    ins = {t for i in inside for t in reads(graph.node[i]) if t and t not in made and t not in weights}
    read_outside = {t for i, n in enumerate(graph.node) if i not in inside for t in reads(n)}
    outs = made & (read_outside | {o.name for o in graph.output})
    return ins, outs


def _ancestors(graph, static, tensors) -> set:
    """Indices of the non-static nodes that ``tensors`` are computed from (theirs included)."""
    producer = _producers(graph)
    out, stack = set(), [producer[t] for t in tensors if t in producer]
    while stack:
        i = stack.pop()
        if i in out or i in static:
            continue
        out.add(i)
        stack.extend(producer[t] for t in reads(graph.node[i]) if t in producer)
    return out


def cut_points(model) -> list[list[str]]:
    """The tensors at which each of :data:`PLAN`'s segments but the last ends (the module's
    docstring); ValueError where the graph lacks the network's module names."""
    g = model.graph
    static = _static_nodes(g)
    graph_inputs = {i.name for i in g.input}
    body_in, _ = _region(g, static, BODY_HEAD)
    hand_in, _ = _region(g, static, HAND_HEAD)
    linears = sorted({int(m.group(1)) for n in g.node
                      for m in [re.match(re.escape(ENCODER) + r"trans_linear(\d+)/", n.name)] if m})
    if not body_in or not hand_in or len(linears) < 2:
        raise ValueError("the graph has no init_stage.body_position_net, init_stage.hand_position_net or "
                         "tgformer.trans_linear* nodes: it is not a HOI-TG export this engine can split "
                         "(use openvino or openvino-bf16)")
    body_features, hand_features = sorted(body_in - graph_inputs), sorted(hand_in - graph_inputs)
    # the hand backbone: the backbone-scoped nodes the hand features come from and the body
    # features do not (the export scopes both ResNets under init_stage.backbone); the hand crops it
    # reads are made in f32, from the f32 hand boxes
    hand_net = {i for i in _ancestors(g, static, hand_features) - _ancestors(g, static, body_features)
                if g.node[i].name.startswith(BACKBONE)}
    made = {o for i in hand_net for o in g.node[i].output}
    weights = _weights(g, static)
    crops = sorted({t for i in hand_net for t in reads(g.node[i])
                    if t and t not in made and t not in weights and t not in graph_inputs})
    _, first_out = _region(g, static, f"{ENCODER}trans_linear{linears[0]}/")
    last_in, _ = _region(g, static, f"{ENCODER}trans_linear{linears[-1]}/")
    cuts = [body_features, crops, hand_features, sorted(first_out), sorted(last_in - graph_inputs)]
    if not all(cuts):
        raise ValueError("the hand backbone or the encoder's first or last linear has nothing to cut at")
    return cuts


def partition(model, cuts: list[list[str]], plan=PLAN) -> list[Segment]:
    """Segments of ``model`` (shape-inferred ONNX): segment k holds the nodes the tensors ``cuts[k]``
    need that no earlier segment holds; the last one holds the rest. Weight-only nodes are copied
    into every segment that reads them."""
    from onnx import helper

    g = model.graph
    producer = _producers(g)
    static = _static_nodes(g)
    owner: dict[int, int] = {}
    for k, outs in enumerate(cuts):
        stack = [producer[t] for t in outs if t in producer]
        while stack:
            i = stack.pop()
            if i in owner or i in static:
                continue
            owner[i] = k
            stack.extend(producer[t] for t in reads(g.node[i]) if t in producer)
    for i in range(len(g.node)):
        if i not in static:
            owner.setdefault(i, len(cuts))
    info = {v.name: v for v in list(g.value_info) + list(g.input) + list(g.output)}
    inits = {t.name: t for t in g.initializer}
    graph_outputs = {o.name for o in g.output}
    readers: dict[str, set] = {}
    for i, n in enumerate(g.node):
        for t in reads(n):
            readers.setdefault(t, set()).add(i)
    segments = []
    for k, (name, precision) in enumerate(plan[: len(cuts) + 1]):
        nodes = [i for i, s in owner.items() if s == k]
        made = {o for i in nodes for o in g.node[i].output}
        read = {t for i in nodes for t in reads(g.node[i]) if t}
        copied, work = set(), [t for t in read if producer.get(t) in static]
        while work:  # the weight-only nodes this segment reads, and theirs
            i = producer[work.pop()]
            if i not in copied:
                copied.add(i)
                for t in reads(g.node[i]):
                    if t:
                        read.add(t)
                        if producer.get(t) in static:
                            work.append(t)
        weights = {o for i in copied for o in g.node[i].output}
        ins = sorted(t for t in read if t not in made and t not in inits and t not in weights)
        outs = sorted(t for t in made if t in graph_outputs or any(owner.get(r) != k for r in readers.get(t, ())))
        missing = [t for t in ins + outs if t not in info]
        if missing:
            raise ValueError(f"segment {name}: no type for tensors {missing[:3]} (run shape inference first)")
        sub = helper.make_graph([g.node[i] for i in sorted(copied | set(nodes))], name,
                                [info[t] for t in ins], [info[t] for t in outs],
                                [inits[t] for t in read if t in inits])
        proto = helper.make_model(sub, opset_imports=model.opset_import)
        proto.ir_version = model.ir_version
        segments.append(Segment(name, precision, proto, ins, outs))
    return segments


def sum_blocks_by_rows(model) -> int:
    """Rewrite ``ReduceSum(Reshape(x, [b, c, O, R, O, R]), axes=[3, 5])`` (the network's RoIAlign:
    the sum over each bin's R x R samples) as two sums over contiguous axes (each row's R columns,
    then each bin's R rows): the same numbers to float rounding; OpenVINO's reduction over the two
    strided axes took 4 ms a hand. In place; -> how many."""
    from onnx import helper, numpy_helper

    g = model.graph
    producer = {o: n for n in g.node for o in n.output}

    def const(name):
        n = producer.get(name)
        if n is not None and n.op_type == "Constant" and n.attribute and n.attribute[0].HasField("t"):
            return numpy_helper.to_array(n.attribute[0].t)
        init = next((t for t in g.initializer if t.name == name), None)
        return None if init is None else numpy_helper.to_array(init)

    done = 0
    for n in list(g.node):
        if n.op_type != "ReduceSum" or len(n.input) < 2:
            continue
        keep = next((a.i for a in n.attribute if a.name == "keepdims"), 1)
        axes, reshape = const(n.input[1]), producer.get(n.input[0])
        if keep != 0 or axes is None or sorted(axes.tolist()) != [3, 5] or reshape is None or reshape.op_type != "Reshape":
            continue
        shape = producer.get(reshape.input[1])
        if shape is None or shape.op_type != "Concat" or len(shape.input) != 6:
            continue
        parts = [const(t) for t in shape.input[2:]]
        if any(v is None or v.size != 1 for v in parts):
            continue
        o1, r1, o2, r2 = (int(v.ravel()[0]) for v in parts)
        if r1 != r2 or o1 != o2:
            continue
        r = r1
        # two sums over contiguous axes instead of one over two strided ones (Reshape's 0 keeps a dim)
        t1, t2, s1, s2 = (n.output[0] + k for k in ("__cols", "__cols_sum", "__shape1", "__shape2"))
        ax1, ax2 = n.output[0] + "__axis4", n.output[0] + "__axis3"
        for name, arr in ((s1, [0, 0, o1 * r, o1, r]), (s2, [0, 0, o1, r, o1]), (ax1, [4]), (ax2, [3])):
            g.initializer.append(numpy_helper.from_array(np.array(arr, np.int64), name))
        at = list(g.node).index(n)
        new = [helper.make_node("Reshape", [reshape.input[0], s1], [t1], name=n.name + "/cols"),
               helper.make_node("ReduceSum", [t1, ax1], [t2], name=n.name + "/cols_sum", keepdims=0),
               helper.make_node("Reshape", [t2, s2], [t2 + "__rows"], name=n.name + "/rows"),
               helper.make_node("ReduceSum", [t2 + "__rows", ax2], [n.output[0]], name=n.name + "/rows_sum", keepdims=0)]
        for k, m in enumerate(new):
            g.node.insert(at + k, m)
        g.node.remove(n)
        done += 1
    if done:  # the reshapes (and their shape arithmetic) that fed the sums are dead now
        while True:
            read = {t for m in g.node for t in reads(m)} | {o.name for o in g.output}
            dead = [m for m in g.node if not any(o in read for o in m.output)]
            if not dead:
                break
            for m in dead:
                g.node.remove(m)
    return done


def load_rewritten(path) -> tuple:
    """The ONNX file at ``path`` with :func:`sum_blocks_by_rows` applied: (ModelProto, rewrites)."""
    import onnx

    model = onnx.load(str(path))
    return model, sum_blocks_by_rows(model)


class MixedEngine:
    """The bundle's network as :data:`PLAN`'s segments on OpenVINO's CPU plugin (``openvino-mixed``)."""

    name = "openvino-mixed"

    def __init__(self, bundle, threads: int = 0, plan=PLAN):
        import onnx
        import openvino as ov

        from hoitg.core.runtime.openvino_settings import openvino_config, openvino_output_names

        model, self.rewrites = load_rewritten(bundle.onnx_path)
        model = onnx.shape_inference.infer_shapes(model)
        self.output_names = [o.name for o in model.graph.output]
        self.segments = partition(model, cut_points(model), plan)
        core = ov.Core()
        self._compiled = []
        for s in self.segments:
            c = core.compile_model(core.read_model(s.proto.SerializeToString()), "CPU",
                                   openvino_config(s.precision, threads))
            self._compiled.append((s, c, openvino_output_names(c, set(s.outputs)), list(c.outputs)))
            s.nodes, s.proto = len(s.proto.graph.node), None  # the compiled model holds what runs: free the copy
        self._local = threading.local()

    def describe(self) -> list[dict]:
        return [{"segment": s.name, "precision": s.precision, "inputs": len(s.inputs), "outputs": len(s.outputs),
                 "nodes": s.nodes} for s in self.segments]

    def run(self, feeds: dict) -> list:
        reqs = getattr(self._local, "reqs", None)
        if reqs is None:
            reqs = self._local.reqs = [c.create_infer_request() for _, c, _, _ in self._compiled]
        env = dict(feeds)
        # no copies between segments: each request's outputs stay valid until its next call, which
        # is the next run; the answer's arrays are copied out
        for (s, _, names, outs), req in zip(self._compiled, reqs):
            res = req.infer({t: env[t] for t in s.inputs}, share_inputs=True, share_outputs=True)
            for n, o in zip(names, outs):
                env[n] = res[o]
        return [np.array(env[n]) for n in self.output_names]
