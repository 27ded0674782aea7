"""The ``[benchmark]`` and ``[forecast_pred]`` tables: how ``vmnbench run`` runs, and how it trains
the predicted-map forecaster."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from vmn.config import ConfigError, from_dict

if TYPE_CHECKING:
    from eval.run_config import RunConfig


@dataclass
class BenchmarkConfig:
    data_root: str = "data"                          # generated datasets are cached here
    checkpoints: str = "checkpoints/default"         # shipped map.pt / forecast-<source>.pt
    perturbations: tuple[str, ...] = ("vertex_jitter", "lateral_shift", "dropout", "false_positive",
                                      "class_flip", "truncation")
    strengths: tuple[float, ...] = (0.25, 0.5, 1.0)
    figure_frames: int = 3
    workers: int = 1    # processes: generation, map prediction, forecaster training, sweep, closed loop
    # Where those stages' work runs (vmn/parallel.py): "local" (`workers` processes here) or "ray"
    # (Ray tasks on the cluster at ray_address, else RAY_ADDRESS, else one started on this machine;
    # pip install "vmnbench[ray]"; workers > 1, and the cluster's free CPUs set how many run at
    # once). Both give the same files and metrics.
    executor: Literal["local", "ray"] = "local"
    ray_address: str = ""
    closed_loop_episodes: int = 0
    closed_loop_perturbation: str = "lateral_shift"
    closed_loop_strengths: tuple[float, ...] = (0.5, 1.0, 1.5)
    # The coherent-vs-flickering pair (eval/flicker.py): closed_loop_perturbation drawn anew at every
    # perception update beside the same error at every update, on the same episodes. It adds one
    # closed-loop setting (two unless the perturbation is lateral_shift at one of the strengths).
    closed_loop_flicker: bool = False
    closed_loop_flicker_strength: float = 0.0        # 0: the middle of closed_loop_strengths
    real_data: str = ""                              # Argoverse 2 logs: adds the real-data section
    # A map.pt trained elsewhere (e.g. `torchrun ... vmnbench train-map` on a cluster) with this
    # run's [map_model] architecture: the run predicts with it instead of training one or using
    # the shipped one (eval/provenance.py run_map).
    map_checkpoint: str = ""
    # Scenes without sensors whose train split joins the run's own training scenes for the no-map and
    # GT-map forecasters (they read tracks and maps only, so such scenes cost ~2 s each; the
    # predicted-map forecaster needs the sensors for its maps and learns on the run's own scenes).
    # Generated with seed forecast_extra_seed + the run's seed, like the run's [data] otherwise.
    forecast_extra_scenes: int = 0
    forecast_extra_seed: int = 19
    # The class protocol (vmn/protocol.py): the classes every map setting hands the forecasters and
    # the planner. "auto" takes the classes the map model under test predicts (the paper's three
    # with --pred-maps); else a protocol name ("paper", "lanes") or a list of classes.
    map_classes: str | tuple[str, ...] = "auto"
    # Where the models train and VectorMapNet predicts: cpu, cuda, cuda:N or auto (vmn.device).
    # On a GPU the map model predicts in the main process; the sweep and the closed loop stay on
    # the CPU's workers.
    device: str = "cpu"
    # The ablation pred-noscore (forecasting/map_sources.py): a fourth forecaster, trained and scored
    # on the predicted maps with every score set to 1, so that the report says what the mapper's
    # instance and vertex confidences buy the forecaster. The closed loop keeps the scored maps.
    score_ablation: bool = False
    # The settings pred+bev and bev (forecasting/map_sources.py, forecasting/bev_tokens.py): two more
    # forecasters that attend to the map model's BEV features, with and without its vector map.
    # predict-map writes the features in the same pass as the maps (maps/bev-<split>/); pred+bev
    # begins like pred (from the GT-map forecaster, [forecast_pred]), bev from the no-map one. Not
    # with --pred-maps (another mapper's maps come without features). The closed loop stays on
    # vector maps.
    bev_settings: bool = False

    def __post_init__(self):
        from eval.resources import resolve_path

        self.checkpoints = str(resolve_path(self.checkpoints))   # the installed copy when not in the cwd
        if self.workers < 1:
            raise ConfigError(f"benchmark.workers: expected at least 1 process, got {self.workers}")
        if self.executor == "ray" and self.workers < 2:
            raise ConfigError("benchmark.workers: the Ray executor fans out the stages that run in more than one "
                              f"process: give workers > 1 (--workers N; the cluster's free CPUs, not N, set how many "
                              f"tasks run at once), got {self.workers}")
        if self.ray_address and self.executor != "ray":
            raise ConfigError(f"benchmark.ray_address: a Ray cluster's address is for executor = \"ray\", "
                              f"got executor = {self.executor!r}")
        if self.forecast_extra_scenes < 0 or self.forecast_extra_seed < 0:
            raise ConfigError(f"benchmark.forecast_extra_scenes, forecast_extra_seed: expected numbers >= 0, got "
                              f"{self.forecast_extra_scenes} and {self.forecast_extra_seed}")
        if not all(strength > 0 for strength in self.closed_loop_strengths):
            raise ConfigError(f"benchmark.closed_loop_strengths: expected strengths above 0 (0 is the ground-truth "
                              f"map, which the closed loop drives anyway), got {self.closed_loop_strengths}")
        if self.closed_loop_flicker_strength < 0:
            raise ConfigError(f"benchmark.closed_loop_flicker_strength: expected a strength above 0, or 0 for the "
                              f"middle of closed_loop_strengths, got {self.closed_loop_flicker_strength}")
        if self.closed_loop_flicker:
            from forecasting.perturb import COHERENT_PERTURBATIONS

            if self.closed_loop_perturbation not in COHERENT_PERTURBATIONS:
                raise ConfigError(f"benchmark.closed_loop_flicker: closed_loop_perturbation "
                                  f"{self.closed_loop_perturbation!r} has no coherent variant; expected one of "
                                  f"{', '.join(COHERENT_PERTURBATIONS)}")
            if self.closed_loop_flicker_strength == 0 and not self.closed_loop_strengths:
                raise ConfigError("benchmark.closed_loop_flicker_strength: 0 takes the middle of "
                                  "closed_loop_strengths, which is empty; give a strength")
        from vmn.device import resolve_device

        try:
            resolve_device(self.device)
        except ValueError as err:
            raise ConfigError(f"benchmark.device: {err}") from None
        if self.map_classes != "auto":
            from vmn.protocol import class_set

            self.map_classes = class_set(self.map_classes, "benchmark.map_classes")

    @property
    def forecast_settings(self) -> tuple[str, ...]:
        """The map settings the run trains a forecaster for, in training order (gt before the
        predicted ones: a warm-started predicted-map forecaster begins from it; none before bev)."""
        return (("none", "gt", "pred") + (("pred-noscore",) if self.score_ablation else ())
                + (("pred+bev", "bev") if self.bev_settings else ()))

    def extra_scenes(self, seed: int) -> dict | None:
        """The forecasters' extra training scenes of a run with ``seed``: {"scenes", "seed"}, or None."""
        if self.forecast_extra_scenes == 0:
            return None
        return {"scenes": self.forecast_extra_scenes, "seed": self.forecast_extra_seed + seed}

    @property
    def torch_device(self):
        from vmn.device import resolve_device

        return resolve_device(self.device)


PRED_INITS = ("scratch", "gt")


@dataclass
class PredForecastConfig:
    """The ``[forecast_pred]`` table: how ``vmnbench run`` trains the predicted-map forecaster.

    The defaults train it like the other two. ``init = "gt"`` starts it from this run's
    ground-truth-map forecaster (weights and RTS regions), so that it learns how predicted
    maps differ from true ones instead of learning maps from scratch on noisy ones.
    """

    init: str = "scratch"
    train: dict = dataclasses.field(default_factory=dict)   # [forecast_train] fields that differ for it

    def __post_init__(self):
        if self.init not in PRED_INITS:
            raise ConfigError(f"forecast_pred.init: expected one of {', '.join(PRED_INITS)}, got {self.init!r}")
        if not isinstance(self.train, dict):
            raise ConfigError(f"forecast_pred.train: expected a table of [forecast_train] fields, got {self.train!r}")


def extra_scenes_config(config: RunConfig, scenes: int) -> RunConfig:
    """``config`` for the forecasters' extra training scenes: ``scenes`` train scenes, no val or
    test, no sensors; every other [data] and [sensors] setting is the run's."""
    return config.with_table("data", train_scenes=scenes, val_scenes=0, test_scenes=0).with_table(
        "sensors", cameras=False, lidar=False)


def pred_forecast_setup(config: RunConfig) -> tuple[RunConfig, str]:
    """The config the ``pred`` forecaster trains with (``[forecast_train]`` updated by
    ``[forecast_pred.train]``) and how it starts (``PredForecastConfig.init``)."""
    from forecasting.train import ForecastTrainConfig

    pred = config.forecast_pred
    train = {**config.table("forecast_train"), **pred.train}
    from_dict(ForecastTrainConfig, train, "forecast_pred.train")   # refuses a key [forecast_train] lacks
    return config.with_tables(forecast_train=train), pred.init
