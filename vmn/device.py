"""The device a model runs on: ``--device cpu`` (the default everywhere), ``cuda``, ``cuda:N``
or ``auto`` (the first GPU when torch sees one, else the CPU).

Only the models move. Frames are read and encoded on the CPU (numpy), each batch is moved to
the device, and what comes back for post-processing (decoded polylines, forecasts) is moved
back, so every result is the same Python object whatever ran the network. On the CPU the
numbers are bit-identical to a run without this option; on a GPU they differ in the last bits,
as GPU kernels round differently.
"""
from __future__ import annotations

import argparse

import torch


def resolve_device(name: str) -> torch.device:
    """``name`` as a ``torch.device``, or a ValueError a user can act on."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"expected cpu, cuda, cuda:N or auto, got {name!r}") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"expected cpu, cuda, cuda:N or auto, got {name!r}")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{name!r}: torch sees no CUDA GPU here (this torch build: "
                             f"{torch.__version__}; scripts/setup.sh installs the CPU build)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"{name!r}: there are {torch.cuda.device_count()} CUDA GPUs")
    return device


def training_device(device: torch.device | str, world_size: int) -> torch.device:
    """The device a trainer runs on; training under ``torchrun`` (world size > 1) stays on the CPU,
    whose gloo process group is the one ``vmn.distributed`` joins."""
    device = resolve_device(device) if isinstance(device, str) else device
    if world_size > 1 and device.type != "cpu":
        raise ValueError(f"device {device}: training under torchrun runs on the CPU (gloo); on a GPU, train "
                         "in one process")
    return device


def cuda_rng_state(device: torch.device) -> dict:
    """The entry a resumable checkpoint adds for a GPU run: CUDA's generator drives dropout and
    noise draws there, the CPU's elsewhere (torch.get_rng_state, saved in any case)."""
    return {"cuda_rng": torch.cuda.get_rng_state(device)} if device.type == "cuda" else {}


def restore_cuda_rng(state: dict, device: torch.device) -> None:
    if device.type == "cuda" and "cuda_rng" in state:
        torch.cuda.set_rng_state(state["cuda_rng"], device)


def to_cpu(state):
    """A state dict (nested dicts and lists of tensors) with every tensor on the CPU: checkpoints
    are written so, whatever device trained them."""
    if torch.is_tensor(state):
        return state.cpu()
    if isinstance(state, dict):
        return {key: to_cpu(value) for key, value in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(to_cpu(value) for value in state)
    return state


def add_device_argument(parser: argparse.ArgumentParser, default: str | None = "cpu", help: str | None = None) -> None:
    """The ``--device`` option of the commands that run a model (``default`` None: the config's)."""
    def parse(text: str) -> torch.device:
        try:
            return resolve_device(text)
        except ValueError as err:   # argparse shows the message of this type only
            raise argparse.ArgumentTypeError(str(err))

    parser.add_argument("--device", default=None if default is None else torch.device(default), type=parse,
                        help=help or "where the model runs: cpu (default), cuda, cuda:N, or auto (a GPU if "
                                     "torch sees one); data loading stays on the CPU")
