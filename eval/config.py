"""Run configuration: a TOML file (a path, or a shipped preset's name such as ``default``; see
``eval/resources.py``) plus ``--set key=value`` overrides."""
from __future__ import annotations

import json
import platform
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eval.resources import presets, resolve_config
from eval.run_config import RunConfig
from vmn.config import ConfigError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib


#: The config's tables, each parsed into its section of ``RunConfig`` (``eval/run_config.py``) by
#: the dataclass of the package that owns it.
TABLES = ("data", "sensors", "map_model", "map_train", "forecast_data", "forecast_model", "forecast_train",
          "forecast_pred", "benchmark", "closed_loop", "planner", "preset")


@dataclass
class PresetConfig:
    """``[preset]``: what a config is for, which no stage reads. A smoke test (``configs/quick.toml``:
    tiny models, a few scenes) only shows that the pipeline runs; its numbers judge no map, and
    its report must say so. ``base`` is read by ``load_config`` alone: the config (a preset's name,
    or a file beside this one) whose values this file's values override, key by key, so that a
    preset such as ``configs/large.toml`` holds only what it changes."""

    smoke_test: bool = False
    base: str | None = None


def load_config(path: str | Path | None, overrides: list[str] = ()) -> RunConfig:
    """The config (``RunConfig``: its tables and their typed sections). ``path`` is a TOML file or a
    shipped preset's name (``eval.resources.resolve_config``). ``overrides`` are ``section.key=value`` with TOML values.
    A table outside ``TABLES`` (a typo such as ``map_trian``) is refused, whichever command runs."""
    config = _read_config(path, chain=()) if path is not None else {}
    for override in overrides:
        key, sep, raw = override.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {override!r}: expected key=value, e.g. map_train.epochs=3")
        *parents, leaf = key.strip().split(".")
        node = config
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {override!r}: {part!r} is a value, not a table")
        node[leaf] = _parse_value(raw.strip())
    unknown = sorted(name for name in config if name not in TABLES or not isinstance(config[name], dict))
    if unknown:
        raise ConfigError(f"[{unknown[0]}]: not a config table (a typo?); the tables are {', '.join(TABLES)}")
    return RunConfig(config)


def _read_config(path: str | Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    """One config file as nested dicts, its ``[preset] base`` (if any) read first and overridden
    by this file's values. ``chain`` is the files already being read, to refuse a cycle."""
    path = resolve_config(path)
    if path.is_dir():
        raise ConfigError(f"{path}: a directory, not a config file")
    if not path.is_file():
        shipped = presets()
        raise ConfigError(f"{path}: no such config file" + (f" (the shipped presets: {', '.join(shipped)})"
                                                             if shipped else ""))
    try:
        config = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: invalid TOML ({err})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    base = config.get("preset", {}).pop("base", None) if isinstance(config.get("preset"), dict) else None
    if base is None:
        return config
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: [preset] base must be a config's name or path, got {base!r}")
    if path.resolve() in chain:
        raise ConfigError(f"{path}: [preset] base makes a cycle ({' -> '.join(p.name for p in chain + (path,))})")
    beside = path.parent / base
    parent = _read_config(beside if beside.is_file() else base, chain + (path.resolve(),))
    return _merged(parent, config)


def _merged(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``override``'s values put in, sub-table by sub-table (a table is merged, any
    other value, lists too, replaces)."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merged(merged[key], value)
        else:
            merged[key] = value
    return merged


def _parse_value(raw: str):
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw  # a bare word is taken as a string


def write_run_info(out_dir: Path, config: RunConfig, seed: int, command: str) -> None:
    """Record what produced a run: resolved config, seed, versions, git commit."""
    from importlib.metadata import PackageNotFoundError, version

    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        package_version = version("vmnbench")
    except PackageNotFoundError:
        package_version = "unknown"
    info = {
        "command": command,
        "seed": seed,
        "config": config.tables,
        "vmnbench_version": package_version,
        "git_commit": git_commit(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
    }
    (out_dir / "run.json").write_text(json.dumps(info, indent=2, default=str) + "\n", encoding="utf-8")


def git_commit() -> str | None:
    try:
        result = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                                cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return None
    return result.stdout.strip() or None
