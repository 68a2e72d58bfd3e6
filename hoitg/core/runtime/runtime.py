"""The inference runtime: a bundle's network on onnxruntime or OpenVINO, chosen by measurement.

:class:`Runtime` takes stacked numpy crops and returns the bundle's named outputs; ``auto``
times every runtime installed here on the bundle's probe inputs and keeps the fastest within
the tolerance of onnxruntime fp32 (:func:`choose_engine`). The service's micro-batcher is in
``hoitg.service.batcher``.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from hoitg.core.bundle.bundle import Bundle
from hoitg.core.runtime.openvino_settings import openvino_config, openvino_output_names

log = logging.getLogger("hoitg.runtime")


# openvino-mixed: bf16 for the backbones and the encoder's layers, f32 where the numbers are metres
# (hoitg.core.runtime.mixed); bf16 candidates are tried only on CPUs with bf16 units
# cuda: onnxruntime's CUDA provider, offered where the installed onnxruntime has it (onnxruntime-gpu
# in place of onnxruntime, and a CUDA GPU): configured as the provider's documentation says, not
# tested here (no GPU on the machines this was built on)
RUNTIMES = ("auto", "ort", "openvino", "openvino-mixed", "openvino-bf16", "cuda")
CUDA_PROVIDERS = [("CUDAExecutionProvider", {"device_id": 0}), "CPUExecutionProvider"]


class RuntimeDeviates(RuntimeError):
    pass


class _OrtEngine:
    name = "ort"

    def __init__(self, bundle: Bundle, threads: int, providers=None):
        from hoitg.core.runtime.onnx_session import open_session

        self.session = open_session(bundle.onnx_path, threads, RuntimeError, providers)
        self.output_names = [o.name for o in self.session.get_outputs()]

    def run(self, feeds: dict) -> list:
        return self.session.run(self.output_names, feeds)


class _OpenVinoEngine:
    """OpenVINO's CPU plugin on the same ONNX file; ``precision`` f32 or bf16 (its inference
    precision hint: bf16 runs the AMX / AVX-512-BF16 units)."""

    def __init__(self, bundle: Bundle, threads: int, precision: str = "f32"):
        import openvino as ov

        self.name = "openvino" if precision == "f32" else f"openvino-{precision}"
        core = ov.Core()
        try:  # the RoIAlign's bin sums rewritten as two contiguous sums (hoitg.core.runtime.mixed): ~6 ms less
            from hoitg.core.runtime.mixed import load_rewritten

            model = core.read_model(load_rewritten(bundle.onnx_path)[0].SerializeToString())
        except ImportError:  # no onnx package: the file as it is
            model = core.read_model(str(bundle.onnx_path))
        self.compiled = core.compile_model(model, "CPU", openvino_config(precision, threads))
        # the bundle's own output names, as onnxruntime reports them
        self.output_names = openvino_output_names(self.compiled, set(bundle.manifest.get("outputs", {})))
        self._outputs = list(self.compiled.outputs)
        import threading

        self._local = threading.local()  # an infer request per thread

    def run(self, feeds: dict) -> list:
        req = getattr(self._local, "req", None)
        if req is None:
            req = self._local.req = self.compiled.create_infer_request()
        res = req.infer(feeds)
        return [np.array(res[o]) for o in self._outputs]


def bf16_cpu() -> bool:
    from hoitg.core.runtime.machine import cpu_info

    isa = set(cpu_info()["isa"])
    return bool(isa & {"avx512_bf16", "amx_bf16"})


def cuda_available() -> bool:
    import onnxruntime as ort

    return "CUDAExecutionProvider" in ort.get_available_providers()


def make_engine(name: str, bundle: Bundle, threads: int = 0, providers=None):
    if name == "ort":
        return _OrtEngine(bundle, threads, providers)
    if name == "cuda":
        if not cuda_available():
            raise RuntimeError("this onnxruntime has no CUDAExecutionProvider: replace onnxruntime with "
                               "onnxruntime-gpu of the same version on a machine with a CUDA GPU")
        eng = _OrtEngine(bundle, threads, CUDA_PROVIDERS)
        eng.name = "cuda"
        if eng.session.get_providers()[0] != "CUDAExecutionProvider":
            raise RuntimeError(f"onnxruntime fell back to {eng.session.get_providers()} (no usable CUDA device)")
        return eng
    if name in ("openvino", "openvino-bf16", "openvino-mixed"):
        try:
            import openvino  # noqa: F401
        except ImportError:
            raise RuntimeError("OpenVINO is not installed: pip install -e '.[openvino]'") from None
        if name == "openvino-mixed":
            try:
                import onnx  # noqa: F401
            except ImportError:
                raise RuntimeError("openvino-mixed splits the ONNX graph with the onnx package: "
                                   "pip install -e '.[openvino]'") from None
            from hoitg.core.runtime.mixed import MixedEngine

            return MixedEngine(bundle, threads)
        return _OpenVinoEngine(bundle, threads, "f32" if name == "openvino" else "bf16")
    raise ValueError(f"unknown runtime {name!r}: choose one of {'|'.join(RUNTIMES)}")


def probe_feeds(bundle: Bundle) -> list:
    """Real network inputs made without torch: the bundle's probe set (crops of synthetic scenes,
    ``probe/``) where it has one, else two blurred-noise photos with a person's and an object's
    masks through the service's own preprocessing (a weak test of precision: see
    hoitg.model.export.probe_set). -> [(crop [1,5,S,S], object ids [1])]; the deviation of a
    runtime is measured on these."""
    from hoitg.core.prepare import prepare_inputs
    from hoitg.core.bundle.probe import bundle_probe_crops, masked_photo

    stored = bundle_probe_crops(bundle)
    if stored:
        return stored
    out = []
    for seed, oid in ((0, 7), (1, 15 % len(bundle.catalog))):
        jpg, hm, om = masked_photo(960, 720, seed)
        prep, _, _, _ = prepare_inputs(jpg, hm, om, None, None, bundle.catalog.names[oid], 20, oid,
                                       pre=bundle.preprocessing)
        out.append((prep.crop[None], np.array([oid])))
    return out


def probe_source(bundle: Bundle) -> str:
    if bundle.manifest.get("probe"):
        return f"the bundle's probe set ({len(bundle.manifest['probe']['crops'])} crops of synthetic scenes)"
    return "two noise photos (the bundle has no probe set: 'hoitg export-probe' adds one)"


def measure(engine, feeds_list, reference=None, runs: int = 5) -> dict:
    """Median ms at batch 1 and, against ``reference`` outputs, the human vertices' and object
    keypoints' mean deviation (mm)."""
    outs, times = [], []
    for feeds in feeds_list:
        outs.append(dict(zip(engine.output_names, engine.run(feeds))))
    for _ in range(runs):
        t = time.perf_counter()
        engine.run(feeds_list[0])
        times.append(time.perf_counter() - t)
    res = {"runtime": engine.name, "median_ms": round(1000 * float(np.median(times)), 1)}
    if hasattr(engine, "describe"):  # openvino-mixed: which segment runs in which precision
        res["segments"] = [f"{d['segment']}:{d['precision']}" for d in engine.describe()]
    if reference is not None:
        dv = [np.linalg.norm(o["human_vertices"] - r["human_vertices"], axis=-1).mean() for o, r in zip(outs, reference)]
        dk = [np.linalg.norm(o["object_keypoints_refined"] - r["object_keypoints_refined"], axis=-1).mean()
              for o, r in zip(outs, reference)]
        res.update(mean_vertex_dev_mm=round(1000 * float(np.mean(dv)), 3),
                   mean_object_keypoint_dev_mm=round(1000 * float(np.mean(dk)), 3))
    return res, outs


def choose_engine(bundle: Bundle, threads: int = 0, wanted: str = "auto", tolerance_mm: float | None = None,
                  allow_deviation: bool = False, runs: int = 9):
    """-> (engine, report). ``auto``: every runtime available here on the bundle's probe inputs;
    the fastest whose mean vertex deviation from onnxruntime fp32 is under the tolerance (the
    bundle spec's ``runtime.tolerance_mm``, 1 mm by default). An explicit runtime that deviates is refused
    (RuntimeDeviates) unless ``allow_deviation``."""
    if wanted not in RUNTIMES:
        raise ValueError(f"unknown runtime {wanted!r}: choose one of {'|'.join(RUNTIMES)}")
    tol = tolerance_mm if tolerance_mm is not None else bundle.spec.runtime.tolerance_mm
    ort_engine = make_engine("ort", bundle, threads)
    if wanted == "ort":
        return ort_engine, {"chosen": "ort", "why": "asked for (--runtime ort)", "tolerance_mm": tol, "table": []}
    import importlib.util

    if wanted == "auto" and importlib.util.find_spec("openvino") is None and not cuda_available():
        return ort_engine, {"chosen": "ort", "why": "the only runtime installed here (pip install -e '.[openvino]' "
                                                    "adds OpenVINO)", "tolerance_mm": tol, "table": []}
    feeds = [network_feeds(bundle, c, i) for c, i in probe_feeds(bundle)]
    ref_stats, ref = measure(ort_engine, feeds, None, runs)
    ref_stats.update(mean_vertex_dev_mm=0.0, mean_object_keypoint_dev_mm=0.0, status="reference")
    table = [ref_stats]
    names = (["openvino"] + (["openvino-mixed", "openvino-bf16"] if bf16_cpu() else [])
             + (["cuda"] if cuda_available() else [])) if wanted == "auto" else [wanted]
    engines = {"ort": ort_engine}
    for name in names:
        try:
            eng = make_engine(name, bundle, threads)
            stats, _ = measure(eng, feeds, ref, runs)
        except Exception as e:  # not installed, fails to load or to run: skipped with the reason
            table.append({"runtime": name, "status": f"skipped: {str(e).splitlines()[0][:160]}"})
            if wanted != "auto":
                raise RuntimeError(f"runtime {name} cannot run this bundle: {e}") from e
            continue
        ok = stats["mean_vertex_dev_mm"] <= tol
        stats["status"] = "ok" if ok else f"deviates ({stats['mean_vertex_dev_mm']:.2f} mm > {tol:g} mm)"
        table.append(stats)
        if ok or allow_deviation:
            engines[name] = eng
        elif wanted != "auto":
            raise RuntimeDeviates(f"runtime {name} deviates from onnxruntime fp32 by {stats['mean_vertex_dev_mm']:.2f} "
                                  f"mm (mean vertex) on this bundle, over the {tol:g} mm tolerance; use --runtime auto, "
                                  "or --allow-deviation to run it anyway")
    usable = [t for t in table if t["runtime"] in engines]
    # an explicit runtime is what runs, whatever onnxruntime's time (the reference is only measured)
    best = min(usable, key=lambda t: t["median_ms"]) if wanted == "auto" else \
        next(t for t in table if t["runtime"] == wanted)
    why = ("asked for" if wanted != "auto" else
           f"the fastest of {', '.join(t['runtime'] for t in usable)} within {tol:g} mm of onnxruntime fp32")
    for t in table:
        log.info("runtime %-14s %8s ms  dev %s mm  %s", t["runtime"], t.get("median_ms", "-"),
                 t.get("mean_vertex_dev_mm", "-"), t.get("status", ""))
    log.info("runtime chosen: %s (%s)", best["runtime"], why)
    return engines[best["runtime"]], {"chosen": best["runtime"], "why": why, "tolerance_mm": tol, "table": table,
                                      "probe": probe_source(bundle)}


def network_feeds(bundle: Bundle, crops, ids) -> dict:
    """The network's four inputs for stacked crops of the given objects."""
    keypoints, graphs = bundle.catalog.network_arrays()
    ids = np.asarray(ids, np.int64)
    return {"image": np.ascontiguousarray(crops, np.float32), "object_id": ids,
            "object_keypoints": keypoints[ids], "object_adjacency": graphs[ids]}


class Runtime:
    """A bundle and its inference engine (onnxruntime by default; ``runtime`` picks another, or
    ``auto`` measures them, see :func:`choose_engine`); ``run`` takes stacked numpy inputs."""

    def __init__(self, bundle: Bundle, threads: int = 0, providers=None, runtime: str = "ort",
                 tolerance_mm: float | None = None, allow_deviation: bool = False):
        self.bundle = bundle
        if runtime == "ort" or providers:
            self.engine = make_engine("ort", bundle, threads, providers)
            self.report = {"chosen": "ort", "why": "the default" if runtime == "ort" else "providers given",
                           "table": []}
        else:
            self.engine, self.report = choose_engine(bundle, threads, runtime, tolerance_mm, allow_deviation)
        self.output_names = self.engine.output_names

    @property
    def session(self):  # the onnxruntime session, where the engine is onnxruntime
        return getattr(self.engine, "session", None)

    def feeds(self, crops: np.ndarray, object_ids: np.ndarray) -> dict:
        return network_feeds(self.bundle, crops, object_ids)

    def run(self, crops: np.ndarray, object_ids: np.ndarray) -> dict:
        outs = self.engine.run(self.feeds(crops, object_ids))
        return dict(zip(self.output_names, outs))

    def warmup(self) -> float:
        t = time.perf_counter()
        px = self.bundle.preprocessing.crop_px
        self.run(np.zeros((1, 5, px, px), np.float32), np.zeros(1, np.int64))
        return time.perf_counter() - t
