"""Powdery-mildew classification: config schema, DataModule (split → balance → augment) and LightningModule."""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.loggers import TensorBoardLogger
from torch import nn
from torchmetrics.classification import (
    BinaryAccuracy,
    BinaryAUROC,
    BinaryConfusionMatrix,
    BinaryF1Score,
    BinaryPrecision,
    BinaryRecall,
)

from greenhouse_vision.datasets.augment import AugmentConfig, standard_suite, strong_suite
from greenhouse_vision.datasets.leaves import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    RESIZE_MODES,
    VARIANTS,
    LeafImages,
    balance,
    check_image_size,
    class_counts,
    index_images,
    split_records,
)
from greenhouse_vision.datasets.synthetic.leaves import SyntheticLeafSpec, write_synthetic_leaves
from greenhouse_vision.models import build_model, list_models
from greenhouse_vision.models.checkpoint import load_weights
from greenhouse_vision.preprocess import resize_mode
from greenhouse_vision.trainers.checkpoints import model_state_dict
from greenhouse_vision.trainers.common import (
    CheckpointConfig,
    OptimConfig,
    RunConfig,
    build_optimizer,
    check_loader_sizes,
    make_loader,
)
from greenhouse_vision.trainers.config import to_dict
from greenhouse_vision.trainers.metrics import Collector, best_threshold, binary_at
from greenhouse_vision.trainers.selection import choose_epoch
from greenhouse_vision.trainers.tasks import TrainedModel

__all__ = [
    "MildewConfig",
    "MildewDataModule",
    "MildewTask",
    "RefitPlan",
    "CONFIG",
    "build",
    "build_fold",
    "fold_count",
    "load",
    "refit_plan",
    "untrained",
]

log = logging.getLogger(__name__)


@dataclass
class MildewModelConfig:
    """``build_model(name, num_classes=2, **args)``; ``checkpoint_path`` loads a user's weights (never downloaded)."""

    name: str = "mobilenetv3_small"
    args: dict[str, Any] = field(default_factory=dict)
    checkpoint_path: str | None = None


@dataclass
class SyntheticLeaves:
    """The embedded procedural set used when ``data.source`` is empty (written once under ``root``)."""

    root: str = "data/synthetic_leaves"
    count: int = 1200
    image_size: int = 256
    positive_fraction: float = 1 / 6
    seed: int = 0


@dataclass
class MildewDataConfig:
    """Where images come from and how the training split is balanced and augmented.

    ``source``: an image folder or ``labels.csv``; empty uses the synthetic leaves. ``classes`` maps folder
    names / labels to ``negative`` and ``positive``. ``consensus``: an optional extra labelled set (e.g. the
    experts' consensus images) tested separately. ``resize``: how a photo becomes the network's square
    (`greenhouse_vision.preprocess.resize_image`): ``letterbox`` (the whole photo, aspect kept, padded),
    ``stretch`` (the whole photo, aspect changed) or ``centre_crop`` (the central square only: the reference
    thesis's "Resizing", kept so its tables can be compared).

    Small sets are used fully: with ``refit`` (``None``: when the source holds fewer than ``small_data``
    photos) the validation split only chooses the epoch count (`trainers.selection.choose_epoch`), then a
    fresh model trains on train + validation for that many epochs, its learning-rate schedule spanning them, and
    that model is the run's ``best.ckpt`` (the chosen one stays as ``selected.ckpt``). The decision threshold moves from
    0.5 only when the validation split holds at least ``threshold_min_per_class`` photos of each class: on
    fewer, the accuracy-maximising threshold is mostly noise (at 45 photos one photo is 2 % accuracy).
    ``folds`` ≥ 2 chooses the epoch count by cross-validation instead: train + validation is split (by group,
    stratified) into that many folds, a model trains on all but each in turn, the epoch with the best mean
    fold accuracy is chosen, its mean and spread over the folds are reported, and the refit follows (K + 1
    trainings in all).
    """

    source: str | None = None
    synthetic: SyntheticLeaves = field(default_factory=SyntheticLeaves)
    classes: dict[str, list[str]] = field(
        default_factory=lambda: {"negative": ["healthy"], "positive": ["powdery_mildew"]}
    )
    class_names: tuple[str, str] = ("healthy", "powdery_mildew")
    image_size: int = 1056
    resize: str = "letterbox"
    variant: str = "augment"
    split: tuple[float, float, float] = (0.75, 0.15, 0.10)
    split_seed: int = 0
    strong_copies: int = 6
    strong_negative_fraction: float = 6 / 7
    batch_size: int = 16
    num_workers: int = 2
    verify: bool = True
    consensus: str | None = None
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    refit: bool | None = None
    small_data: int = 2000
    threshold_min_per_class: int = 200
    folds: int = 0


@dataclass
class MildewConfig(RunConfig):
    task: str = "mildew"
    model: MildewModelConfig = field(default_factory=MildewModelConfig)
    data: MildewDataConfig = field(default_factory=MildewDataConfig)
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(name="sgd", lr=0.001, weight_decay=5e-4))
    checkpoint: CheckpointConfig = field(default_factory=lambda: CheckpointConfig("val/accuracy", "max"))

    def __post_init__(self):
        check_loader_sizes("data", self.data.batch_size, self.data.num_workers)
        check_image_size(self.data.image_size)
        if self.data.resize not in RESIZE_MODES:
            raise ValueError(f"unknown data.resize {self.data.resize!r}; valid modes: {list(RESIZE_MODES)}")
        if self.data.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.data.variant!r}; valid variants: {list(VARIANTS)}")
        if self.data.folds == 1 or self.data.folds < 0:
            raise ValueError(f"data.folds is 0 (the validation split chooses) or ≥ 2, got {self.data.folds}")
        if self.data.folds >= 2 and self.data.refit is False:
            raise ValueError("data.folds ≥ 2 chooses the epoch count for a refit: it needs data.refit true or null")
        if self.data.small_data < 0 or self.data.threshold_min_per_class < 1:
            raise ValueError(
                "data.small_data must be ≥ 0 and data.threshold_min_per_class ≥ 1, got "
                f"{self.data.small_data} and {self.data.threshold_min_per_class}"
            )


def build_classifier(model: dict) -> nn.Module:
    if model["name"] not in list_models("classifier"):
        raise ValueError(f"unknown classifier {model['name']!r}; valid classifiers: {list_models('classifier')}")
    try:
        network = build_model(model["name"], num_classes=2, **model["args"])
    except TypeError as error:
        raise ValueError(f"model.args: {error}") from error
    if model.get("checkpoint_path"):
        load_weights(network, model["checkpoint_path"])
    return network


def load(checkpoint: dict, path: str | Path) -> TrainedModel:
    """The task table's loader: a trained classifier and its hyper-parameters (image size, class names,
    normalisation and the validation-chosen ``decision_threshold``)."""
    hparams = dict(checkpoint["hyper_parameters"])
    network = build_classifier({**hparams["model"], "checkpoint_path": None})
    network.load_state_dict(model_state_dict(checkpoint))
    # checkpoints before the threshold moved to the hyper-parameters kept it as a buffer of the task module
    if "decision_threshold" not in hparams:
        threshold = checkpoint["state_dict"].get("decision_threshold")
        hparams["decision_threshold"] = 0.5 if threshold is None else float(threshold)
    hparams["resize"] = resize_mode(hparams.get("resize"))  # checkpoints from before the mode were centre-cropped
    return _trained(network.eval(), hparams, str(path), trained=True)


def untrained(config: MildewConfig) -> TrainedModel:
    """The classifier a config builds (random weights unless ``model.checkpoint_path``), for export and timing."""
    hparams = {
        "model": asdict(config.model),
        "image_size": config.data.image_size,
        "resize": config.data.resize,
        "class_names": config.data.class_names,
        "mean": IMAGENET_MEAN,
        "std": IMAGENET_STD,
        "decision_threshold": 0.5,
        "config": to_dict(config),
    }
    network = build_classifier(asdict(config.model)).eval()
    return _trained(network, hparams, "config", trained=bool(config.model.checkpoint_path))


def _trained(network: nn.Module, hparams: dict, source: str, trained: bool) -> TrainedModel:
    @torch.inference_mode()
    def run_feeds(feeds: dict) -> dict:
        return {"probabilities": network(torch.from_numpy(feeds["image"])).softmax(1).numpy()}

    return TrainedModel("mildew", network, hparams, source, trained, run_feeds)


class MildewDataModule(L.LightningDataModule):
    """Index → group-aware stratified split → balance the training split → albumentations → tensors."""

    def __init__(
        self, config: MildewDataConfig, seed: int = 0, refit: bool = False, fold: tuple[int, int] | None = None
    ):
        super().__init__()
        self.config = config
        self.seed = seed
        self.refit = refit  # train on train + validation, validate on nothing
        self.fold = fold  # (k, K): validate on fold k of train + validation, train on the other K − 1
        self.train_set = self.val_set = self.test_set = self.consensus_set = None
        self.counts: dict[str, dict[str, int]] = {}
        self.photo_count = 0

    def _source(self) -> Path:
        c = self.config
        if c.source:
            return Path(c.source)
        s = c.synthetic
        spec = SyntheticLeafSpec(s.count, s.image_size, s.positive_fraction, seed=s.seed)
        trainer = self.trainer
        show = trainer is None or (trainer.is_global_zero and trainer.progress_bar_callback is not None)
        return write_synthetic_leaves(s.root, spec, progress=show)

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is not None:
            return
        c = self.config
        records = index_images(self._source(), c.classes, verify=c.verify)
        self.photo_count = len(records)
        train, val, test = split_records(records, c.split, seed=c.split_seed)
        if self.refit:
            train, val = train + val, []
        elif self.fold is not None:
            k, count = self.fold
            parts = split_records(train + val, [1.0] * count, seed=c.split_seed)
            train, val = [r for i, part in enumerate(parts) if i != k for r in part], parts[k]
        samples = balance(train, c.variant, self.seed, c.strong_copies, c.strong_negative_fraction)
        name = "train + val" if self.refit else "train"
        self.counts = class_counts({name: train, f"{name} ({c.variant})": samples, "val": val, "test": test})
        standard, strong = standard_suite(c.augment), strong_suite(c.augment)
        self.train_set = LeafImages(samples, c.image_size, standard, strong, resize=c.resize, seed=self.seed)
        self.val_set = LeafImages(val, c.image_size, resize=c.resize) if val else None
        self.test_set = LeafImages(test, c.image_size, resize=c.resize)
        if c.consensus:
            consensus = index_images(c.consensus, c.classes, verify=c.verify)
            self.consensus_set = LeafImages(consensus, c.image_size, resize=c.resize)
            self.counts["consensus"] = class_counts({"consensus": consensus})["consensus"]
        self._report()

    def _report(self) -> None:
        lines = ["| split | negative | positive | strong-augmented |", "|---|---|---|---|"]
        lines += [f"| {k} | {v['negative']} | {v['positive']} | {v['strong']} |" for k, v in self.counts.items()]
        table = "\n".join(lines)
        trainer = self.trainer
        if trainer is None or trainer.is_global_zero:
            print(f"class counts ({self.config.variant}):\n{table}")
        if trainer is not None and trainer.is_global_zero:
            folder = Path(trainer.default_root_dir)
            folder.mkdir(parents=True, exist_ok=True)
            (folder / "class_counts.json").write_text(json.dumps(self.counts, indent=2))
            if isinstance(trainer.logger, TensorBoardLogger):
                trainer.logger.experiment.add_text("data/class_counts", table)

    def _loader(self, dataset, shuffle: bool) -> torch.utils.data.DataLoader:
        return make_loader(dataset, self.config.batch_size, self.config.num_workers, shuffle)

    def train_dataloader(self):
        return self._loader(self.train_set, True)

    def val_dataloader(self):
        return [] if self.val_set is None else self._loader(self.val_set, False)

    def wants_refit(self) -> bool:
        """Whether this run refits on train + validation (after `setup`: it depends on the photo count)."""
        refit = self.config.refit
        if self.config.folds >= 2:
            return True
        return self.photo_count < self.config.small_data if refit is None else bool(refit)

    def test_dataloader(self):
        loaders = [self._loader(self.test_set, False)]
        if self.consensus_set is not None:
            loaders.append(self._loader(self.consensus_set, False))
        return loaders


def _binary_metrics() -> nn.ModuleDict:
    return nn.ModuleDict(
        {
            "accuracy": BinaryAccuracy(),
            "precision": BinaryPrecision(),
            "recall": BinaryRecall(),
            "f1": BinaryF1Score(),
            "roc_auc": BinaryAUROC(),
            "confusion": BinaryConfusionMatrix(),
        }
    )


class MildewTask(L.LightningModule):
    """Cross-entropy training of a two-class classifier; accuracy, precision, recall, F1, FNR, ROC-AUC."""

    def __init__(
        self,
        model: dict,
        optim: dict,
        image_size: int,
        class_names: tuple[str, str],
        test_sets: list[str],
        task: str = "mildew",
        mean: tuple = IMAGENET_MEAN,
        std: tuple = IMAGENET_STD,
        config: dict | None = None,
        decision_threshold: float = 0.5,
        resize: str = "letterbox",
        threshold_min_per_class: int = 200,
    ):
        super().__init__()
        self.save_hyperparameters()
        self.model = build_classifier(model)
        self.loss = nn.CrossEntropyLoss()
        self.val_metrics = _binary_metrics()
        self.test_metrics = nn.ModuleList(_binary_metrics() for _ in test_sets)
        self.val_scores = Collector()
        self.test_scores = nn.ModuleList(Collector() for _ in test_sets)
        self._wrong: list[tuple[torch.Tensor, int, float]] = []

    @classmethod
    def from_config(cls, config: MildewConfig) -> MildewTask:
        test_sets = ["test"] + (["consensus"] if config.data.consensus else [])
        return cls(
            model=asdict(config.model),
            optim=asdict(config.optim),
            image_size=config.data.image_size,
            resize=config.data.resize,
            class_names=tuple(config.data.class_names),
            test_sets=test_sets,
            config=to_dict(config),
            threshold_min_per_class=config.data.threshold_min_per_class,
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.model(images)

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        # testing the best checkpoint (or resuming) uses the threshold chosen with those weights
        hparams = checkpoint.get("hyper_parameters") or {}
        if "decision_threshold" in hparams:
            self.hparams.decision_threshold = float(hparams["decision_threshold"])
        checkpoint["state_dict"].pop("decision_threshold", None)  # the buffer of older checkpoints

    def _step(self, batch, split: str, dataloader_idx: int = 0) -> torch.Tensor | None:
        """The one step of every split: logits, the loss (train, val) and the split's metrics and scores."""
        images, labels = batch
        logits = self(images)
        if split == "train":
            loss = self.loss(logits, labels)
            accuracy = (logits.argmax(1) == labels).float().mean()
            self.log("train/loss", loss, prog_bar=True, batch_size=len(labels))
            self.log("train/accuracy", accuracy, batch_size=len(labels))
            return loss
        probability = logits.softmax(1)[:, 1]
        if split == "test":
            self._update(self.test_metrics[dataloader_idx], logits, labels)
            self.test_scores[dataloader_idx].update(probability, labels)
            return None
        self.log("val/loss", self.loss(logits, labels), batch_size=len(labels), sync_dist=True)
        self._update(self.val_metrics, logits, labels)
        self.val_scores.update(probability, labels)
        wrong = (logits.argmax(1) != labels).nonzero().flatten()
        for i in wrong[: max(0, 16 - len(self._wrong))].tolist():
            self._wrong.append((images[i].detach().cpu(), int(labels[i]), float(probability[i])))
        return None

    def training_step(self, batch, batch_idx: int) -> torch.Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch, batch_idx: int) -> None:
        self._step(batch, "val")

    def test_step(self, batch, batch_idx: int, dataloader_idx: int = 0) -> None:
        self._step(batch, "test", dataloader_idx)

    def _update(self, metrics: nn.ModuleDict, logits: torch.Tensor, labels: torch.Tensor) -> None:
        probability = logits.softmax(1)[:, 1]
        for metric in metrics.values():
            metric.update(probability, labels)

    def _compute(self, metrics: nn.ModuleDict) -> dict[str, float]:
        values = {k: m.compute() for k, m in metrics.items()}
        confusion = values.pop("confusion")
        out = {k: float(v) for k, v in values.items()}
        out["false_negative_rate"] = 1.0 - out["recall"]
        for metric in metrics.values():
            metric.reset()
        return out | {"_confusion": confusion}

    def on_validation_epoch_end(self) -> None:
        values = self._compute(self.val_metrics)
        confusion = values.pop("_confusion")
        for key, value in values.items():
            self.log(f"val/{key}", value, prog_bar=key == "accuracy")
        scores, labels = self.val_scores.compute()
        self.val_scores.reset()
        # P(mildew) threshold with the best validation accuracy, a hyper-parameter the checkpoint carries: a model
        # trained on a balanced list meets unbalanced fields, so test metrics are reported at 0.5 and at this one.
        # It moves only when validation holds enough of each class; on fewer it is mostly noise.
        fewest = int(min((labels == 1).sum(), (labels == 0).sum())) if len(labels) else 0
        moved = fewest >= int(self.hparams.get("threshold_min_per_class", 200))
        threshold, accuracy = best_threshold(scores, labels) if moved else (0.5, values["accuracy"])
        self.hparams.decision_threshold = float(threshold)
        self.log("val/threshold", threshold)
        self.log("val/threshold_moved", float(moved))
        self.log("val/accuracy_at_threshold", accuracy)
        self._figures("val", confusion)
        self._wrong = []

    def on_test_epoch_end(self) -> None:
        for name, metrics in zip(self.hparams.test_sets, self.test_metrics):
            if not metrics["accuracy"].update_called:
                continue
            values = self._compute(metrics)
            confusion = values.pop("_confusion")
            for key, value in values.items():
                self.log(f"test/{name}/{key}", value, add_dataloader_idx=False)
            threshold = float(self.hparams.decision_threshold)
            at = binary_at(*self.test_scores[self.hparams.test_sets.index(name)].compute(), threshold)
            for key, value in at.items():
                self.log(f"test/{name}/{key}_at_val_threshold", value, add_dataloader_idx=False)
            self.log(f"test/{name}/val_threshold", threshold, add_dataloader_idx=False)
            tn, fp, fn, tp = (int(v) for v in confusion.flatten())
            for key, value in (("tn", tn), ("fp", fp), ("fn", fn), ("tp", tp)):
                self.log(f"test/{name}/{key}", float(value), add_dataloader_idx=False)
            self._figures(f"test/{name}", confusion)

    def _figures(self, tag: str, confusion: torch.Tensor) -> None:
        if not isinstance(self.logger, TensorBoardLogger) or not self.trainer.is_global_zero:
            return
        from greenhouse_vision.trainers.metrics import confusion_figure, image_grid_figure

        writer = self.logger.experiment
        writer.add_figure(
            f"{tag}/confusion_matrix", confusion_figure(confusion, self.hparams.class_names), self.global_step
        )
        if tag == "val" and self._wrong:
            mean = torch.tensor(self.hparams.mean).view(3, 1, 1)
            std = torch.tensor(self.hparams.std).view(3, 1, 1)
            images = [(image * std + mean).clamp(0, 1) for image, _, _ in self._wrong]
            titles = [f"true {self.hparams.class_names[y]}\nP(mildew) {p:.2f}" for _, y, p in self._wrong]
            writer.add_figure("val/misclassified", image_grid_figure(images, titles), self.global_step)

    def configure_optimizers(self):
        steps = self.trainer.estimated_stepping_batches
        return build_optimizer(self.parameters(), OptimConfig(**self.hparams.optim), steps)


CONFIG = MildewConfig


def build(config: MildewConfig) -> tuple[MildewTask, MildewDataModule]:
    return MildewTask.from_config(config), MildewDataModule(config.data, seed=config.seed)


@dataclass
class RefitPlan:
    """A second fit on train + validation: the fresh task and data, how many epochs, and what to report."""

    task: MildewTask
    datamodule: MildewDataModule
    epochs: int
    report: dict


def refit_plan(config: MildewConfig, datamodule: MildewDataModule, selected: dict) -> RefitPlan | None:
    """The refit of a small set (see `MildewDataConfig`), or None. ``selected`` is the chosen checkpoint's
    contents (or cross-validation's stand-in): the epoch count is `choose_epoch` on its ``curve`` when there is
    one, else its ``epoch`` + 1; its decision threshold is kept where validation could move it."""
    if not datamodule.wants_refit():
        return None
    # cross-validation hands its smallest fold's counts; the validation split's own otherwise
    val = selected.get("val_counts") or datamodule.counts.get("val", {})
    curve = selected.get("curve")  # the validation curve of the selection fit, when it ran whole
    photos = val.get("negative", 0) + val.get("positive", 0)
    epochs = (choose_epoch(curve, config.checkpoint.mode, photos) if curve else int(selected["epoch"])) + 1
    fewest = min(val.get("negative", 0), val.get("positive", 0))
    need = config.data.threshold_min_per_class
    hparams = selected.get("hyper_parameters") or {}
    threshold = float(hparams.get("decision_threshold", 0.5)) if fewest >= need else 0.5
    reason = (
        f"chosen on validation ({fewest} or more photos of each class, at least {need})"
        if fewest >= need
        else f"kept at 0.5: validation holds {val.get('negative', 0)} healthy / {val.get('positive', 0)} mildew "
        f"photos, fewer than {need} of each"
    )
    task = MildewTask.from_config(config)
    task.hparams.decision_threshold = threshold
    refit = MildewDataModule(config.data, seed=config.seed, refit=True)
    report = {
        "photos": datamodule.photo_count,
        "small_data": config.data.small_data,
        "epochs": epochs,
        "validation_curve": curve,
        "decision_threshold": threshold,
        "threshold_reason": reason,
    }
    return RefitPlan(task, refit, epochs, report)


def fold_count(config: MildewConfig) -> int:
    """How many cross-validation folds choose the epoch count (0: the validation split does)."""
    return config.data.folds


def build_fold(config: MildewConfig, fold: int) -> tuple[MildewTask, MildewDataModule]:
    """The task and data of cross-validation fold ``fold`` of ``config.data.folds``."""
    return MildewTask.from_config(config), MildewDataModule(config.data, config.seed, fold=(fold, config.data.folds))


def classification_markdown(metrics: dict, source) -> str:
    """`classify_images`' metrics as a table and the validation-threshold line, for a person."""
    keys = ("accuracy", "precision", "recall", "f1", "false_negative_rate", "roc_auc")
    counts = ("tn", "fp", "fn", "tp")
    values = [f"{metrics[k]:.4f}" for k in keys] + [str(metrics[k]) for k in counts]
    return "\n".join(
        [
            f"**{metrics['count']} images from {source}**",
            "",
            "| " + " | ".join(keys) + " | tn | fp | fn | tp |",
            "|" + "---|" * (len(keys) + 4),
            "| " + " | ".join(values) + " |",
            "",
            f"at the checkpoint's validation-chosen threshold P(mildew) ≥ {metrics['val_threshold']:.3f}: accuracy "
            f"{metrics['accuracy_at_val_threshold']:.4f}, precision {metrics['precision_at_val_threshold']:.4f}, "
            f"recall {metrics['recall_at_val_threshold']:.4f}",
        ]
    )


def classify_images(checkpoint: str | Path, source: str | Path, batch_size: int = 16, progress: bool = True) -> dict:
    """Run a trained classifier on an image folder or ``labels.csv``; metrics and per-image probabilities."""
    from tqdm import tqdm

    from greenhouse_vision.trainers.tasks import load_model

    trained = load_model(checkpoint, task="mildew")
    model, hparams = trained.network, trained.hparams
    data = hparams["config"]["data"]
    records = index_images(source, data["classes"], verify=True)
    dataset = LeafImages(
        records, hparams["image_size"], mean=hparams["mean"], std=hparams["std"], resize=hparams["resize"]
    )
    metrics = _binary_metrics()
    probabilities = []
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size)
    with torch.inference_mode():
        for images, labels in tqdm(loader, desc="classifying", unit="batch", disable=not progress):
            probability = model(images).softmax(1)[:, 1]
            for metric in metrics.values():
                metric.update(probability, labels)
            probabilities += probability.tolist()
    values = {k: m.compute() for k, m in metrics.items()}
    tn, fp, fn, tp = (int(v) for v in values.pop("confusion").flatten())
    summary = {k: float(v) for k, v in values.items()}
    summary |= {"false_negative_rate": 1 - summary["recall"], "tn": tn, "fp": fp, "fn": fn, "tp": tp}
    summary["count"] = len(records)
    threshold = hparams["decision_threshold"]
    scores = torch.tensor(probabilities)
    truth = torch.tensor([r.label for r in records])
    summary |= {f"{k}_at_val_threshold": v for k, v in binary_at(scores, truth, threshold).items()}
    summary["val_threshold"] = threshold
    images = [{"path": r.path, "label": r.label, "p_mildew": p} for r, p in zip(records, probabilities)]
    return {"checkpoint": str(checkpoint), "source": str(source), "metrics": summary, "images": images}
