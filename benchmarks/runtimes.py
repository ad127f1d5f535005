"""The text detector's runtime levers (issue 26): onnxruntime against OpenVINO, float32 against static int8.

    python benchmarks/runtimes.py [--runs 8] [--calibration 8] [--threads 1,2]

The project's own detector graph (rapidocr's PP-OCRv6 small detector, subnormal weights flushed) on one
IE Tower dev frame resized as the default reads it (longer side 960: a 960x544 input). Median wall
milliseconds of ``--runs`` runs after one warm-up, per runtime and thread count, in one process, one
after the other; the largest difference of each probability map from onnxruntime float32's. int8:
onnxruntime's static quantisation (QDQ, calibrated on ``--calibration`` IE Tower frames), per tensor
and per channel, on onnxruntime and on OpenVINO (whose CPU plugin runs a QDQ graph's quantised operations
in int8: VNNI or AMX-INT8 where the CPU has them). Each variant is loaded and timed in a child process of
its own, so a variant that does not load, or crashes its process, is reported as such, not timed.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from functools import partial
from pathlib import Path

import numpy as np
from common import DATA, arguments, command, markdown_table, require, write
from onnxruntime.capi.onnxruntime_pybind11_state import InvalidGraph

from textinplace.images import load_image
from textinplace.text.onnx_models import DETECTOR_FILE, shipped_model
from textinplace.text.spotter import PPOCRDetector


def median_ms(run, x: np.ndarray, runs: int) -> float:
    """Median wall milliseconds of ``run(x)`` over ``runs`` calls after a warm-up."""
    run(x)
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        run(x)
        times.append(time.perf_counter() - start)
    return round(1000 * statistics.median(times), 1)


def onnxruntime_runner(path: Path, threads: int):
    """A function from the (1, 3, H, W) input to the (1, 1, H, W) map, on onnxruntime's CPU provider."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    options.log_severity_level = 3
    session = ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    return lambda x: session.run(None, {name: x})[0]


def openvino_runner(precision: str):
    """A maker of the same on OpenVINO's CPU plugin at inference ``precision`` (``f32``, or ``default``:
    the plugin's own choice, bf16 on a CPU with AMX or AVX-512 BF16)."""

    return partial(_openvino, precision)


def _openvino(precision: str, path: Path, threads: int):
    import openvino as ov

    config = {"INFERENCE_NUM_THREADS": threads} | (
        {} if precision == "default" else {"INFERENCE_PRECISION_HINT": precision}
    )
    compiled = ov.Core().compile_model(str(path), "CPU", config)
    return lambda x: compiled(x)[0]


def measured(make, path: Path, threads: int, x: np.ndarray, runs: int) -> tuple[float, np.ndarray] | str:
    """(median ms, the map of ``x``) of the runner ``make(path, threads)``, or why it does not load."""
    try:
        run = make(path, threads)
        return median_ms(run, x, runs), run(x)
    except (InvalidGraph, RuntimeError) as error:  # a model that does not load is the finding
        return f"does not load: {str(error)[:300]}"


def in_child(make, path: Path, threads: int, x: np.ndarray, runs: int) -> tuple[float, np.ndarray] | str:
    """:func:`measured` in a fresh child process: one runtime's state cannot touch another's timing, and a
    variant that crashes its process is reported (``crashes: ...``) instead of ending the run."""
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as child:
        try:
            return child.submit(measured, make, path, threads, x, runs).result()
        except BrokenProcessPool:
            return "crashes: the process running it died (a segmentation fault or an abort)"


def quantized(path: Path, out: Path, name: str, frames: list[np.ndarray], per_channel: bool) -> Path:
    """``path`` quantised to static int8 (QDQ), calibrated on the (1, 3, H, W) ``frames`` fed as ``name``."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, quantize_static

    class Frames(CalibrationDataReader):
        def __init__(self):
            self.left = iter([{name: f} for f in frames])

        def get_next(self):
            return next(self.left, None)

    quantize_static(str(path), str(out), Frames(), quant_format=QuantFormat.QDQ, per_channel=per_channel)
    return out


def cpu_flags() -> list[str]:
    """The CPU's vector-extension flags that decide int8 and bf16 speed (Linux)."""
    wanted = {"avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8"}
    try:
        flags = next(line for line in open("/proc/cpuinfo") if line.startswith("flags")).split(":")[1].split()
    except (OSError, StopIteration):
        return []
    return sorted(wanted & set(flags))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--calibration", type=int, default=8, help="IE Tower frames the int8 variant calibrates on")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--name", default="runtimes")
    args = arguments(parser, runs=1, calibration=1, threads="1")
    os.environ.setdefault("TEXTINPLACE_THREADS", "1")
    frames = sorted((require(DATA / "ie-tower-dev") / "processed_frames").rglob("*.jpg"))
    detector = PPOCRDetector()
    inputs = [detector.prepare(load_image(p)) for p in frames[:: max(1, len(frames) // args.calibration)]]
    inputs = inputs[: args.calibration]
    query = inputs[0]
    rows, runs = [], []
    with tempfile.TemporaryDirectory() as folder:
        float32 = Path(folder) / "det.onnx"
        model = shipped_model(DETECTOR_FILE)
        float32.write_bytes(model.SerializeToString())
        input_name = model.graph.input[0].name
        reference = onnxruntime_runner(float32, 1)(query)
        image_size = (query.shape[3], query.shape[2])
        reference_boxes = len(detector.boxes(reference, image_size)[0])
        variants = [
            ("onnxruntime", "float32", float32, onnxruntime_runner),
            ("OpenVINO", "float32", float32, openvino_runner("f32")),
            ("OpenVINO", "its default precision", float32, openvino_runner("default")),
        ]
        for label, per_channel in (("int8 QDQ per tensor", False), ("int8 QDQ per channel", True)):
            try:
                path = quantized(float32, Path(folder) / f"{label.split()[-1]}.onnx", input_name, inputs, per_channel)
                variants.append(("onnxruntime", label, path, onnxruntime_runner))
                variants.append(("OpenVINO", label, path, openvino_runner("default")))
            except Exception as error:  # noqa: BLE001 - the variant's failure is the finding
                runs.append(
                    {"runtime": "onnxruntime", "model": label, "error": f"{type(error).__name__}: {error}"[:300]}
                )
        for runtime, label, path, make in variants:
            for threads in (int(t) for t in args.threads.split(",")):
                result = in_child(make, path, threads, query, args.runs)
                if isinstance(result, str):
                    runs.append({"runtime": runtime, "model": label, "threads": threads, "error": result})
                    rows.append([runtime, label, threads, result.split(":")[0], "-", "-"])
                    continue
                ms, found = result
                diff = float(np.abs(found - reference).max())
                boxes = len(detector.boxes(found, image_size)[0])
                runs.append(
                    {
                        "runtime": runtime,
                        "model": label,
                        "threads": threads,
                        "ms": ms,
                        "max_abs_diff": diff,
                        "boxes": boxes,
                    }
                )
                rows.append([runtime, label, threads, ms, f"{diff:.2e}", f"{boxes} / {reference_boxes}"])
                print(rows[-1], flush=True)
    shape = "x".join(str(s) for s in query.shape[2:][::-1])
    payload = {
        "input": shape,
        "runs_each": args.runs,
        "load_average": os.getloadavg(),
        "runs": runs,
        "cpu_flags": cpu_flags(),
        "command": command(),
    }
    header = ["runtime", "model", "threads", "median ms", "max |map - onnxruntime float32|", "boxes (float32's)"]
    errors = "".join(f"\n- {r['model']}: {r['error']}" for r in runs if "error" in r and "threads" not in r)
    note = f"\n\nDetector input {shape}, median of {args.runs} runs; CPU flags {', '.join(cpu_flags())}. `{command()}`"
    note += errors
    write(args.name, payload, markdown_table(header, rows) + note)


if __name__ == "__main__":
    main()
