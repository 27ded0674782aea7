"""Check that an installed vmnbench finds its shipped configs and checkpoints from any folder.

    bash scripts/setup.sh installed /tmp/venv      # pip install . (not editable) into a fresh venv
    cd "$(mktemp -d)" && /tmp/venv/bin/python /path/to/scripts/check_install.py

``.ci/run`` runs it so, from an empty folder. It loads every shipped preset by name, finds
the default config's checkpoints, loads the map model, its card and the forecasters, and runs
``vmnbench generate --config quick --splits test``; it exits 1 naming what failed.
"""
from __future__ import annotations

import contextlib
import io
import json
import sys
import tempfile
from pathlib import Path

EXPECTED_PRESETS = ("default", "large", "paper", "quick")


def main() -> int:
    import eval
    from eval.cli import main as vmnbench
    from eval.config import load_config
    from eval.resources import presets, resolve_path
    from forecasting.inference import load_model as load_forecaster
    from vmn.model.checkpoint import load_model as load_map_model

    package = Path(eval.__file__).resolve().parent
    # A checkout on sys.path (the script's folder, or PYTHONPATH) would prove nothing.
    if Path(sys.prefix).resolve() not in package.parents:
        return _fail(f"eval is imported from {package}, not from the environment {sys.prefix}")
    if any(Path.cwd().iterdir()):
        return _fail(f"run me from an empty folder, not {Path.cwd()}")
    if tuple(presets()) != EXPECTED_PRESETS:
        return _fail(f"shipped presets {presets()}, expected {list(EXPECTED_PRESETS)}")
    configs = {name: load_config(name) for name in EXPECTED_PRESETS}
    checkpoints = resolve_path(configs["default"].benchmark.checkpoints)
    if not (checkpoints / "map.pt").is_file():
        return _fail(f"the default config's checkpoints {checkpoints} hold no map.pt")
    card = json.loads((checkpoints / "map.json").read_text(encoding="utf-8"))
    if "map_model" not in card.get("config", {}) or "test_metrics" not in card:
        return _fail(f"{checkpoints / 'map.json'}: not a map checkpoint's card (no config or test metrics)")
    load_map_model(checkpoints / "map.pt")
    for source in configs["default"].benchmark.forecast_settings:
        load_forecaster(checkpoints / f"forecast-{source}.pt")
    with tempfile.TemporaryDirectory() as scratch, contextlib.redirect_stdout(io.StringIO()):
        # The quick preset's one test scene: the simulator runs too, installed.
        status = vmnbench(["generate", "--config", "quick", "--splits", "test", "--out", str(Path(scratch) / "data")])
    if status != 0:
        return _fail("vmnbench generate --config quick --splits test failed")
    print(f"ok: vmnbench at {package.parent} finds {', '.join(EXPECTED_PRESETS)} and {checkpoints}")
    return 0


def _fail(reason: str) -> int:
    print(f"check_install: {reason}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
