"""Train a Deep Ensemble: T members, one recipe, seeds s, s+1, ... (Section IV.A, V.A of the paper).

Each member is trained by its framework's own trainer (YOLOv5's recipe for original YOLOv5 models,
ultralytics' for the rest), written as ``member<i>.pt``, exported to ``member<i>.onnx`` (verified
against the PyTorch model) and added to ``ensemble.json`` as soon as it is finished. Running the
same command again resumes: members already in the manifest are kept, the rest are trained.

Once every member is trained, the manifest's ``postprocess`` records the settings the ensemble
should run at: Table II's confidence and NMS IoU, and θ_aff from the members' agreement on the
validation split (:func:`~sotif.evaluation.member_calibration.recommend_postprocess`), so that a
trained ensemble does not run at 0.95, where boxes of different members rarely merge. Member score
calibration is left to ``sotif ensemble calibrate``, on data the user chooses.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

from sotif.data.manifest import EnsembleManifest, MemberEntry, load_manifest
from sotif.data.train_data import read_training_data, stage
from sotif.errors import InputError
from sotif.evaluation.member_calibration import recommend_postprocess
from sotif.evaluation.members import score_member, training_ground_truth
from sotif.outputs import prepare_out_dir
from sotif.training.checkpoint import FRAMEWORKS, inspect_checkpoint, require_trust
from sotif.training.export import backend, export_onnx

MANIFEST = "ensemble.json"


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _framework(model: Path, framework: str | None, trusted: bool) -> str:
    """The checkpoint's own framework (and the trust check, before any work); ``framework`` for a yaml."""
    if model.suffix.lower() == ".pt":
        info = inspect_checkpoint(model)
        require_trust(info, trusted)
        if framework is not None and framework != info.framework:
            raise InputError(f"is a {info.framework} checkpoint, not {framework}", source=str(model))
        return info.framework
    if model.suffix.lower() not in (".yaml", ".yml"):
        raise InputError("a model is a checkpoint (.pt) or a model config (.yaml)", source=str(model))
    framework = framework or "ultralytics"
    if framework not in FRAMEWORKS:
        raise InputError(f"unknown framework {framework!r} (choose from {', '.join(FRAMEWORKS)})")
    return framework


def _resumable(path: Path, recipe: dict) -> list[MemberEntry]:
    """Members already trained under ``path`` with the same recipe (the ensemble size may grow)."""
    if not path.is_file():
        return []
    manifest = load_manifest(path)
    same = {k: v for k, v in manifest.recipe.items() if k != "members"}
    wanted = {k: v for k, v in recipe.items() if k != "members"}
    if same != wanted:
        changed = sorted(k for k in set(same) | set(wanted) if same.get(k) != wanted.get(k))
        raise InputError(f"holds an ensemble trained with a different recipe ({', '.join(changed)} differ); "
                         "choose another output folder", source=str(path))
    return manifest.members


def train_ensemble(*, model: str | Path, data: str | Path, out: str | Path, members: int = 5, seed: int = 0,
                   epochs: int = 10, imgsz: int = 640, batch: int = 16, export_imgsz: int | None = None,
                   framework: str | None = None, trusted: bool = False,
                   progress: Callable[[str], None] = _stderr) -> EnsembleManifest:
    """Train (or finish training) ``members`` members under ``out``; returns the manifest."""
    if members < 1 or epochs < 1 or imgsz < 32 or batch < 1:
        raise InputError("members, epochs and batch must be >= 1 and imgsz >= 32")
    model, out = Path(model), Path(out)
    framework = _framework(model, framework, trusted)
    trainer = backend(framework)
    dataset = read_training_data(data)
    recipe = {
        "framework": framework, "model": str(model.resolve()) if model.exists() else str(model),
        "data": str(dataset.source), "epochs": epochs, "imgsz": imgsz, "batch": batch,
        "export_imgsz": export_imgsz or imgsz, "first_seed": seed, "members": members,
        "trainer": trainer.RECIPE,
    }
    prepare_out_dir(out)
    path = out / MANIFEST
    done = [m for m in _resumable(path, recipe) if m.seed is not None and m.seed < seed + members]
    size = export_imgsz or imgsz
    manifest = EnsembleManifest(classes=list(dataset.names), members=list(done), image_size=[size, size],
                                layout=trainer.LAYOUT, name=out.name, recipe=recipe)
    data_yaml = stage(dataset, out / "dataset")
    progress(f"dataset: {dataset.summary()}")
    finished = {m.seed for m in done}
    for i in range(members):
        member_seed = seed + i
        tag = f"member {i + 1}/{members} (seed {member_seed})"
        if member_seed in finished:
            progress(f"{tag}: already trained, kept")
            continue
        weights, onnx = out / f"member{i}.pt", out / f"member{i}.onnx"
        progress(f"{tag}: training {epochs} epochs at {imgsz} px")
        started = time.perf_counter()
        metrics = trainer.train(start=model, trusted=trusted, data_yaml=data_yaml, out=weights, seed=member_seed,
                                epochs=epochs, imgsz=imgsz, batch=batch,
                                progress=lambda line, tag=tag: progress(f"{tag}: {line}"))
        metrics["train_seconds"] = round(time.perf_counter() - started, 1)
        report = export_onnx(weights, onnx, imgsz=size, trusted=True)  # written just now by us
        metrics["export_parity"] = report["max_abs_diff"]
        metrics.update({f"val_{k}": v for k, v in score_member(onnx, dataset).items()})
        manifest.members.append(MemberEntry(onnx=onnx.name, seed=member_seed, weights=weights.name, metrics=metrics))
        manifest.members.sort(key=lambda m: m.seed)
        manifest.save(path)
        progress(f"{tag}: trained in {metrics['train_seconds']} s, val mAP50 {metrics.get('val_mAP50')}")
    if manifest.members:
        manifest.save(path)  # also when nothing was trained: a smaller --members drops the extra entries
        manifest.postprocess, affinity = recommend_postprocess(manifest, training_ground_truth(dataset, "val"))
        manifest.save(path)
        basis = (f"from {affinity['pairs']} pairs of members' boxes on one validation object"
                 if affinity["affinity_threshold"] is not None else f"Table II's: {affinity['reason']}")
        progress(f"post-processing written to the manifest: {manifest.postprocess} (θ_aff {basis})")
    return manifest
