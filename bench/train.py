"""Training throughput (samples/s) of DeepSDF and AttentionSDF models, fp32 and bf16, against GEMM peak.

All figures come from this run: the GEMM peak is a large square matmul in each
precision; a model's FLOP/s are the matmul FLOPs of one training step
(forward + backward, counted by torch's FlopCounterMode) times steps per
second at the median step time (fp32 and bf16 steps alternate, so both see the
same machine load); "of peak" divides by the GEMM peak of the same precision. A training
step is the real one of `sdfrender train` (autocast for bf16, clamped L1,
code regularizer, Adam). Then a quality check: a model (--quality-spec, the
CPU-size DeepSDF by default) trained for --epochs on 8 synthetic shapes in fp32
and in bf16 from the same seed, final losses compared.

    python bench/train.py [--steps 10] [--epochs 60] [--quality-spec deepsdf-cpu]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sdfrender_model.network import AutoDecoder  # noqa: E402
from sdfrender_model.samples import ShapeSamples  # noqa: E402
from sdfrender_model.spec import resolve_spec  # noqa: E402
from sdfrender_model.training import TrainOptions, clamped_l1, train  # noqa: E402

MODELS = ["deepsdf", "deepsdf-cpu", "attention-self", "attention-self-cpu"]
SCENES, SAMPLES_PER_SCENE = 8, 1024  # 8192 samples per pass, the default --chunk-samples of training
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


GEMM_SHAPES = ((1024, 1024, 1024), (2048, 2048, 2048), (4096, 4096, 4096), (SCENES * SAMPLES_PER_SCENE, 512, 512))


def gemm_peak(dtype: torch.dtype, repeats: int = 5, shapes: tuple[tuple[int, int, int], ...] = GEMM_SHAPES) -> float:
    """Best FLOP/s over ``shapes`` (m, k, n): by default square GEMMs and the paper model's own layer shape."""
    best = 0.0
    for m, k, n in shapes:
        a, b = torch.randn(m, k, dtype=dtype), torch.randn(k, n, dtype=dtype)
        torch.mm(a, b)
        for _ in range(repeats):
            start = time.perf_counter()
            torch.mm(a, b)
            best = max(best, 2 * m * k * n / (time.perf_counter() - start))
    return best


def training_step(model, optimizer, points, sdf, index, precision):
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        predicted = model(points, index)
    loss = clamped_l1(predicted.float(), sdf, 0.1) + 1e-4 * model.codes.regularization(index).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def throughputs(name: str, steps: int) -> dict[str, tuple[float, float]]:
    """Per precision, (samples per second, matmul FLOP per second) of training steps.

    The fp32 and bf16 steps alternate and each precision's median step time is
    used, so that the ratio of the two is measured under the same machine load."""
    spec = resolve_spec(name)
    points = torch.rand(SCENES, SAMPLES_PER_SCENE, 3) * 2 - 1
    sdf = points.norm(dim=-1) - 0.5
    index = torch.arange(SCENES)
    runs, flops, times = {}, {}, {precision: [] for precision in DTYPES}
    for precision in DTYPES:
        torch.manual_seed(0)
        model = AutoDecoder.build(spec.network, spec.training, SCENES).train()
        runs[precision] = (model, torch.optim.Adam(model.parameters(), lr=1e-4))
        counter = FlopCounterMode(display=False)
        with counter:
            training_step(*runs[precision], points, sdf, index, precision)
        flops[precision] = counter.get_total_flops()
        training_step(*runs[precision], points, sdf, index, precision)
    for _ in range(steps):
        for precision in DTYPES:
            start = time.perf_counter()
            training_step(*runs[precision], points, sdf, index, precision)
            times[precision].append(time.perf_counter() - start)
    return {
        precision: (SCENES * SAMPLES_PER_SCENE / statistics.median(times[precision]), flops[precision] / statistics.median(times[precision]))
        for precision in DTYPES
    }


def synthetic_samples(count: int) -> ShapeSamples:
    """Spheres and boxes of different sizes with exact SDFs (no dataset needed)."""
    generator = torch.Generator().manual_seed(0)
    positive, negative, ids = [], [], []
    for shape in range(count):
        points = torch.rand(40000, 3, generator=generator) * 2 - 1
        size = 0.3 + 0.05 * shape
        if shape % 2:
            sdf = points.norm(dim=-1) - size
        else:
            q = points.abs() - torch.tensor([size, 0.6 * size, 0.4 * size])
            sdf = q.clamp(min=0).norm(dim=-1) + q.max(dim=-1).values.clamp(max=0)
        rows = torch.cat([points, sdf[:, None]], dim=1)
        positive.append(rows[sdf > 0])
        negative.append(rows[sdf <= 0])
        ids.append(f"synthetic/{shape}")
    return ShapeSamples(ids, positive, negative)


def final_loss(spec_name: str, precision: str, epochs: int) -> tuple[float, float]:
    spec = resolve_spec(spec_name)
    samples = synthetic_samples(8)
    with tempfile.TemporaryDirectory() as experiment:
        start = time.perf_counter()
        options = TrainOptions(device="cpu", precision=precision, progress=False, stop_after_epoch=epochs)
        summary = train(spec, samples, Path(experiment), options)
        return summary["sdf_loss"], time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--quality-spec", default="deepsdf-cpu", help="the model of the fp32/bf16 quality check")
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {SCENES} x {SAMPLES_PER_SCENE} samples per step")
    peaks = {precision: gemm_peak(dtype) for precision, dtype in DTYPES.items()}
    for precision, peak in peaks.items():
        print(f"GEMM peak {precision}: {peak / 1e9:.0f} GFLOP/s")
    print(f"{'model':<22}{'precision':>10}{'samples/s':>12}{'GFLOP/s':>10}{'of peak':>9}{'bf16/fp32':>11}")
    for name in MODELS:
        rates = throughputs(name, args.steps)
        for precision, (samples, flops) in rates.items():
            ratio = f"{samples / rates['fp32'][0]:.2f}x" if precision == "bf16" else ""
            print(f"{name:<22}{precision:>10}{samples:>12.0f}{flops / 1e9:>10.0f}{flops / peaks[precision]:>9.0%}{ratio:>11}", flush=True)
    print(f"quality: {args.quality_spec}, 8 synthetic shapes, {args.epochs} epochs, same seed")
    fp32_loss, fp32_seconds = final_loss(args.quality_spec, "fp32", args.epochs)
    bf16_loss, bf16_seconds = final_loss(args.quality_spec, "bf16", args.epochs)
    print(f"  final clamped-L1 loss fp32 {fp32_loss:.5f} ({fp32_seconds:.0f} s), bf16 {bf16_loss:.5f} ({bf16_seconds:.0f} s): "
          f"bf16 is {bf16_loss / fp32_loss - 1:+.1%} vs fp32")


if __name__ == "__main__":
    main()
