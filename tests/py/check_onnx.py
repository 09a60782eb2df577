#!/usr/bin/env python3
"""Test-side check of quadpilot policy files with the reference ONNX tooling.

Why: docs/DESIGN.md §10 requires that a policy file passes onnx's own checker and that onnxruntime
computes the same actions as tract. tests/policy_onnx.rs exports files, runs them through tract, and
hands them here with the rows and tract's actions.

Usage: check_onnx.py MODEL.onnx CASES.json [MODEL.onnx CASES.json ...]
CASES.json: {"rows": [[46 floats], ...], "expected": [[4 floats], ...], "tolerance": 1e-5}

For each model: onnx.checker.check_model(full_check=True) (structure plus strict shape
inference), the quadpilot metadata keys are present, and onnxruntime's actions for all rows at
once (batch = len(rows), exercising the symbolic batch) differ from `expected` by less than
`tolerance` everywhere. Prints one line per model.

Exit status: 0 all good; 1 a check failed; 77 a needed module is missing (the Rust test reports
a skip, naming the module). Install with `pip install -r tests/py/requirements.txt`.
"""

import json
import sys

SKIP = 77


def main(argv):
    if len(argv) < 3 or len(argv) % 2 == 0:
        print(__doc__, file=sys.stderr)
        return 2
    try:
        import numpy as np
        import onnx
        import onnxruntime as ort
    except ImportError as e:
        print(f"missing Python module {e.name!r}: {e}", file=sys.stderr)
        return SKIP

    failed = False
    for model_path, cases_path in zip(argv[1::2], argv[2::2]):
        with open(cases_path) as f:
            cases = json.load(f)
        rows = np.asarray(cases["rows"], dtype=np.float32)
        expected = np.asarray(cases["expected"], dtype=np.float32)
        tolerance = float(cases.get("tolerance", 1e-5))

        model = onnx.load(model_path)
        try:
            onnx.checker.check_model(model, full_check=True)
        except onnx.checker.ValidationError as e:
            print(f"{model_path}: onnx checker refused it: {e}")
            failed = True
            continue
        props = {p.key: p.value for p in model.metadata_props}
        missing = [
            k
            for k in ("quadpilot.format_version", "quadpilot.tasks", "quadpilot.vehicle.mass_kg",
                      "quadpilot.action.control_rate_hz", "quadpilot.provenance.architecture")
            if k not in props
        ]
        if missing:
            print(f"{model_path}: metadata_props lack {missing}")
            failed = True
            continue

        session = ort.InferenceSession(model_path, providers=["CPUExecutionProvider"])
        (got,) = session.run(["action"], {"obs": rows})
        if got.shape != expected.shape:
            print(f"{model_path}: onnxruntime gave shape {got.shape}, expected {expected.shape}")
            failed = True
            continue
        diff = float(np.max(np.abs(got.astype(np.float64) - expected.astype(np.float64))))
        status = "ok" if diff < tolerance else "MISMATCH"
        print(f"{model_path}: checker ok; onnxruntime {ort.__version__} vs tract over "
              f"{len(rows)} rows: max |diff| = {diff:.3e} (tolerance {tolerance:g}) {status}")
        if not diff < tolerance:
            failed = True
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
