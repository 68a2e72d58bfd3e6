"""Does a small model's idle spinning slow the network's next call? (docs/BENCHMARKS.md, session 6)

    python scripts/spin_check.py AUX MAIN [--export DIR] [--runs 15]

AUX / MAIN: 1 lets onnxruntime's intra-op threads spin after a call (its default), 0 does not, for the
person model's two sessions and for the network. Prints the network's call alone, right after the person
model, and the person model's own time (medians, ms), with the CPU.
"""
import argparse
import time

import numpy as np

from hoitg.core.bundle.bundle import Bundle
from hoitg.core.runtime.machine import cpu_info
from hoitg.core.runtime.onnx_session import open_session
from hoitg.core.runtime.runtime import network_feeds

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("aux", type=int, choices=[0, 1])
ap.add_argument("main", type=int, choices=[0, 1])
ap.add_argument("--export", default="exports/default")
ap.add_argument("--runs", type=int, default=15)
args = ap.parse_args()


def random_feed(sess):
    i = sess.get_inputs()[0]
    return {i.name: np.random.rand(*[d if isinstance(d, int) else 1 for d in i.shape]).astype(np.float32)}


b = Bundle.load(args.export)
files = b.manifest["person_model"]["files"]
net = open_session(b.onnx_path, spin=bool(args.main))
det = open_session(b.root / files["detector"], spin=bool(args.aux))
lm = open_session(b.root / files["landmarks"], spin=bool(args.aux))
px = b.preprocessing.crop_px
feeds = network_feeds(b, np.random.rand(1, 5, px, px).astype(np.float32), [3])
dx, lx = random_feed(det), random_feed(lm)
for _ in range(3):
    net.run(None, feeds), det.run(None, dx), lm.run(None, lx)


def median_ms(f):
    return round(1000 * float(np.median([f() for _ in range(args.runs)])), 1)


def timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def alone():
    time.sleep(0.05)  # long enough for any spinning to end
    return timed(lambda: net.run(None, feeds))


def after_person_model():
    det.run(None, dx), lm.run(None, lx)
    return timed(lambda: net.run(None, feeds))


def person_model():
    time.sleep(0.05)
    return timed(lambda: (det.run(None, dx), lm.run(None, lx)))


cpu = cpu_info()
print(f"{cpu['cpu']} ({cpu['cores']} cores) person model {'spins' if args.aux else 'no spin'}, network "
      f"{'spins' if args.main else 'no spin'}: network alone {median_ms(alone)} ms, right after the person model "
      f"{median_ms(after_person_model)} ms, person model {median_ms(person_model)} ms")
