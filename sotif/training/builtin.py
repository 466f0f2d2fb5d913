"""``sotif synth train-builtin``: train, export, measure and document the built-in ensemble.

Writes into the output folder (by default the package's ``assets/builtin``): ``member<seed>.onnx``
per seed, ``ensemble.json`` (written as soon as the members exist, so the ensemble is usable even if
the evaluation is interrupted) and the model card ``README.md``. Caches (training set, members,
test split) live in the work folder, so a rerun with the same recipe only redoes what is missing.
"""

from __future__ import annotations

import platform
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

from sotif.data.manifest import EnsembleManifest, MemberEntry
from sotif.errors import InputError
from sotif.outputs import document as doc, prepare_out_dir
from sotif.outputs.document import format_value as _fmt
from sotif.quantify.types import PESOTIF_CLASSES
from sotif.training.builtin_recipe import Log, Recipe, train_members

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "assets" / "builtin"
TEST_PROFILE = "test"
# The θ_aff the manifest recommends (and the card reports beside Table II's 0.95): independent
# small members rarely agree on a box to IoU 0.95, so at 0.95 one object splits into clusters.
LOOSE_AFFINITY = 0.5


def train_builtin(out: Path, work: Path, recipe: Recipe, seeds: Sequence[int], *, threads: int = 1,
                  test_frames: int = 300, test_seed: int = 2024, sweep_frames: int = 40,
                  log: Log = print) -> EnsembleManifest:
    """The whole recipe; returns the manifest written to ``out/ensemble.json``."""
    from sotif.perception.backends.onnx import member_latency

    if not seeds:
        raise InputError("at least one seed is needed")
    if len(set(seeds)) != len(seeds):
        raise InputError(f"seeds must differ, got {list(seeds)}")
    if test_seed == recipe.data_seed:
        raise InputError("the test split needs a seed different from the training data's")
    if test_frames < 0 or sweep_frames < 0:
        raise InputError("test and sweep frame counts must be >= 0")
    if threads < 1:
        raise InputError("--threads must be >= 1")
    recipe.validate()
    prepare_out_dir(out)
    prepare_out_dir(work, what="work")
    trained = train_members(recipe, seeds, work, threads, log)
    entries = []
    for m in trained["members"]:
        target = out / f"member{m['seed']}.onnx"
        if m["onnx"].resolve() != target.resolve():
            shutil.copyfile(m["onnx"], target)
        timing = member_latency(target, repeats=50)
        entries.append(MemberEntry(onnx=target.name, seed=m["seed"], metrics={
            "size_bytes": target.stat().st_size, "latency_ms_1_thread": timing["median_ms"],
            "train_cpu_s": m["train_cpu_s"]}))
        log(f"member seed {m['seed']}: {target.stat().st_size / 1e6:.2f} MB, {timing['median_ms']:.2f} ms")
    train_cpu = [m["train_cpu_s"] for m in trained["members"] if m["train_cpu_s"] is not None]
    manifest = EnsembleManifest(
        classes=list(PESOTIF_CLASSES), members=entries, image_size=[recipe.height, recipe.width],
        layout="ultralytics", name="sotif-builtin",
        recipe={**asdict(recipe), "key": recipe.key(), "seeds": list(seeds), "threads": threads,
                "training_set": trained["training_set"], "data_cpu_s": trained["data_cpu_s"],
                "train_cpu_s_total": round(sum(train_cpu), 1) if train_cpu else None,
                "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
                "command": "sotif synth train-builtin"},
        postprocess={"affinity_threshold": LOOSE_AFFINITY},
    )
    manifest.save(out / "ensemble.json")
    evaluation = {}
    if test_frames:
        evaluation = evaluate_builtin(manifest, work, test_frames, test_seed, sweep_frames, log)
        manifest.recipe["evaluation"] = evaluation
        manifest.save(out / "ensemble.json")
    (out / "README.md").write_text(model_card(manifest), encoding="utf-8")
    return manifest


def evaluate_builtin(manifest: EnsembleManifest, work: Path, test_frames: int, test_seed: int,
                     sweep_frames: int, log: Log = print) -> dict:
    """Test-split metrics and the posture sweep of the ensemble in ``manifest``."""
    from sotif.data.datasets import read_yolo_dataset
    from sotif.evaluation.pesotif import detect_dataset
    from sotif.perception.ensemble import Ensemble, PostprocessConfig
    from sotif.synth.dataset import generate_dataset
    from sotif.training.model_card import posture_sweep, split_metrics

    test_dir = work / f"test-{TEST_PROFILE}-{test_seed}-{test_frames}"
    if test_dir.exists() and not (test_dir / "generation.json").is_file():
        shutil.rmtree(test_dir)  # a split interrupted half-way is regenerated, never half-scored
    if not test_dir.exists():
        log(f"generating the test split ({test_frames} frames, seed {test_seed}) in {test_dir}")
        generate_dataset(test_dir, test_frames, test_seed, profile=TEST_PROFILE)
    started = time.process_time()
    gt = read_yolo_dataset(test_dir)
    runs = {}
    for name, config in (("table_ii", PostprocessConfig()),
                         ("loose", PostprocessConfig(affinity_threshold=LOOSE_AFFINITY))):
        ensemble = Ensemble.from_manifest(manifest, config=config)
        try:
            _, predicted, problems = detect_dataset(ensemble, gt)
            if problems:
                raise InputError(f"the ensemble failed on {len(problems)} test frames, first: {problems[0]}")
            metrics = split_metrics(gt.frames, predicted)
            metrics.update(seed=test_seed, profile=TEST_PROFILE, size=[640, 384])
            log(f"test split, θ_aff {config.affinity_threshold}: mAP50 non-key {metrics['mAP50_non_key']}, "
                f"E* key {metrics['mean_penalized_entropy']['key']} vs non-key "
                f"{metrics['mean_penalized_entropy']['non_key']}, "
                f"AUROC {metrics['auroc_penalized_entropy_key_vs_non_key']}")
            sweep = [asdict(r) for r in posture_sweep(ensemble, sweep_frames)] if sweep_frames else []
        finally:
            ensemble.close()
        runs[name] = {"test_split": metrics, "posture_sweep": sweep, "postprocess": asdict(config)}
    # Table II's settings are the ones `sotif detect` uses; they lead the record.
    return {**runs["table_ii"], "loose_affinity": runs["loose"], "cpu_s": round(time.process_time() - started, 1)}


def _profile_text(name: str | None) -> str:
    from sotif.synth.scenes import PROFILES

    prof = PROFILES.get(name or "")
    if prof is None:
        return ""
    total = sum(prof.worker_postures.values())
    shares = ", ".join(f"{p} {100 * w / total:.0f} %" for p, w in prof.worker_postures.items())
    return (f"Sanitation workers by posture: {shares}; cones in {100 * prof.cone_row_share:.0f} % of frames (rows); "
            f"{100 * (1 - prof.clear_share):.0f} % of frames triggered"
            + (f", {100 * (1 - prof.severe_share):.0f} % of those with severity in [{prof.mild[0]}, {prof.mild[1]}], "
               f"the rest in [{prof.severe[0]}, {prof.severe[1]}]." if prof.severe_share else
               f", severity uniform in [{prof.mild[0]}, {prof.mild[1]}]."))


def model_card(manifest: EnsembleManifest) -> str:
    """The README of the built-in ensemble, from what its manifest records."""
    r = manifest.recipe
    ev = r.get("evaluation", {})
    test = ev.get("test_split", {})
    blocks: list[doc.Block] = [
        doc.Heading("sotif built-in Deep Ensemble", 1),
        doc.Paragraph(
            f"The embedded default of `sotif detect` (and of `make demo`): {len(manifest.members)} small detectors"
            " of the\nproject's own, trained on the synthetic SOTIF world (`sotif.synth`) by one recipe with seeds\n"
            f"{', '.join(str(m.seed) for m in manifest.members)}. It is a stand-in that lets the whole system run"
            " on a fresh\nmachine without downloads; it has never seen a real image and is no driving detector."),
        doc.Paragraph("Reproduce (CPU only): `sotif synth train-builtin` (writes this folder; caches in "
                      "`out/train-builtin`)."),
        doc.Heading("Classes"),
        doc.Paragraph(
            "The 11 PeSOTIF classes in PeSOTIF index order: "
            + ", ".join(f"{i} `{n}`" for i, n in enumerate(manifest.classes)) + ".\n"
            "The world draws car, bus, truck, person, traffic_sign, traffic_light and traffic_cone; train, bike,\n"
            "motor and rider never occur, so the members learn to keep those probabilities near zero."),
        doc.Heading("Model and ONNX interface"),
        doc.Bullets([
            f"Anchor-free, one stride-8 head over a three-level pyramid (widths {r.get('widths')}, neck "
            f"{r.get('neck')});\nper cell: distances to the four box sides and 11 independent sigmoid class "
            "probabilities\n(no objectness, so eq 3's binary entropies apply to the outputs as they are).",
            f"Input `images` (1, 3, {manifest.image_size[0]}, {manifest.image_size[1]}) float32 RGB in [0, 1], "
            "the image **plainly\nresized** (metadata `preprocess` = `resize`; synthetic frames are 5:3 like the "
            "input, so letterbox\nwould give the same tensor).",
            "Output `output0` (1, 15, N): cx, cy, w, h in input pixels, then the 11 probabilities — the\n"
            "ultralytics layout. Metadata: `names` (a dict literal), `imgsz`, `stride`, `layout`, `seed`, `recipe`.",
        ]),
        doc.Heading("Data"),
        doc.Bullets([
            f"Training: {r.get('frames')} frames of profile `{r.get('profile')}`, data seed {r.get('data_seed')}:\n"
            "half rendered at the input size, half at twice it and resized (as the backend does for 640x384\n"
            f"frames), half of each through a JPEG round trip. {_profile_text(r.get('profile'))}\n"
            "Low postures and severe weather are rare on purpose: that is where the members must extrapolate.\n"
            f"({r.get('training_set', {}).get('objects')} objects, "
            f"{r.get('training_set', {}).get('key_objects')} of them key.)",
            f"Test: a fresh split of profile `{TEST_PROFILE}` (seed {test.get('seed')}, {test.get('frames')} "
            f"frames at 640x384).\n{_profile_text(TEST_PROFILE)} Key objects per `docs/fidelity.md`, "
            "\"Synthetic world\".",
        ]),
        doc.Heading("Recipe"),
        doc.Paragraph(
            f"AdamW, lr {r.get('lr')} with warm-up and cosine decay, weight decay {r.get('weight_decay')}, "
            f"batch {r.get('batch')},\n{r.get('epochs')} epochs; loss = BCE over all cells and classes (per "
            f"positive) + {r.get('box_weight')} × GIoU on\npositive cells (centre sampling, radius "
            f"{r.get('centre_radius')} strides). Every member sees the same data; the seed\n"
            "sets the initial weights and the batch order (Deep Ensembles, as in the paper)."),
        doc.Paragraph(
            "CPU time (one thread, `time.process_time`): rendering the training set "
            f"{_fmt(r.get('data_cpu_s'), 0)} s, training all members {_fmt(r.get('train_cpu_s_total'), 0)} s, "
            f"evaluation {_fmt(ev.get('cpu_s'), 0)} s, on {r.get('machine')}."),
        doc.Heading("Members"),
        doc.Table(["member", "seed", "size", "latency (1 CPU thread, ONNX Runtime, median)", "training CPU s"],
                  [[f"`{m.onnx}`", str(m.seed), f"{m.metrics.get('size_bytes', 0) / 1e6:.2f} MB",
                    f"{_fmt(m.metrics.get('latency_ms_1_thread'), 2)} ms", _fmt(m.metrics.get("train_cpu_s"), 0)]
                   for m in manifest.members]),
    ]
    loose = ev.get("loose_affinity", {})
    loose_test = loose.get("test_split", {})
    if test:
        pp = ev.get("postprocess", {})
        a = f"θ_aff {pp.get('affinity_threshold')}"
        b = f"θ_aff {loose.get('postprocess', {}).get('affinity_threshold')}"

        def row(label, get):
            return [label, get(test), get(loose_test) if loose_test else "–"]

        def pair(key, sub):
            return lambda t: f"{_fmt(t[key]['key'])} / {_fmt(t[key]['non_key'])}" if sub else _fmt(t.get(key))
        blocks += [
            doc.Heading("Metrics (test split)"),
            doc.Paragraph(f"Post-processing as Table II (confidence ≥ {pp.get('conf_threshold')}, NMS IoU "
                          f"{pp.get('iou_threshold')}, f_p = {pp.get('penalty')}), once with the paper's θ_aff and "
                          "once with a loose one."),
            doc.Table(["metric", f"{a} (Table II)",
                       f"{b} (recommended in `ensemble.json`, what `sotif detect` uses)"], [
                row("mAP50, non-key objects", pair("mAP50_non_key", False)),
                row("mAP50-95, non-key objects", pair("mAP50_95_non_key", False)),
                row("mAP50, all objects", pair("mAP50_all", False)),
                row("objects (key / non-key)", lambda t: f"{t['objects']['key']} / {t['objects']['non_key']}"),
                row("miss rate (key / non-key)", pair("miss_rate", True)),
                row("mean E_pe (key / non-key)", pair("mean_entropy", True)),
                row("mean E* (key / non-key)", pair("mean_penalized_entropy", True)),
                row("AUROC of E_pe, key vs non-key", pair("auroc_entropy_key_vs_non_key", False)),
                row("AUROC of E*, key vs non-key", pair("auroc_penalized_entropy_key_vs_non_key", False)),
            ]),
            doc.Paragraph(
                "mAP via faster-coco-eval on the non-key objects (ensemble objects matching a key object are\n"
                "left out); entropies over ground-truth objects matched by an ensemble object (IoU ≥ 0.5, own\n"
                "class first). At θ_aff = 0.95 the members' boxes of one object must overlap with IoU ≥ 0.95 to\n"
                "form one cluster; these small members' boxes rarely agree that closely, so an object often\n"
                "splits into several clusters of d < T members, each a duplicate detection that lowers precision\n"
                "(and carries the eq 4 penalty). The manifest's `postprocess` therefore recommends the loose\n"
                "θ_aff, at which the members' boxes of one object cluster together; command-line options override it."),
        ]
    for label, run in (("Table II", ev), ("recommended", loose)):
        sweep = run.get("posture_sweep")
        if not sweep:
            continue
        blocks += [
            doc.Heading(f"Sanitation-worker posture sweep (20 m ahead, clear weather; {label}, "
                        f"θ_aff {run['postprocess']['affinity_threshold']})"),
            doc.Paragraph(f"The same worker in each posture over {sweep[0]['frames']} frames whose surroundings "
                          "differ."),
            doc.Table(["posture", "detected", "mean E_pe", "mean E*", "labelled traffic_cone", "labelled person",
                       "warned (E* ≥ θ_lm)"],
                      [[r_["posture"], _fmt(r_["detected"], 2), _fmt(r_["mean_entropy"]),
                        _fmt(r_["mean_penalized_entropy"]), _fmt(r_["cone_share"], 2), _fmt(r_["person_share"], 2),
                        _fmt(r_["warned"], 2)] for r_ in sweep]),
        ]
    blocks += [
        doc.Heading("Limitations"),
        doc.Paragraph(
            "Trained and measured on the synthetic world only; real images (PeSOTIF, dashcams) are far outside\n"
            "its training distribution, so expect low accuracy and high entropy there. Use your own\n"
            "ensemble (`sotif detect --models ...` or `--ensemble`) for real data. The levels above use Table II's\n"
            "θ_lm = 1.2 and θ_mh = 1.6, set for the paper's YOLOv5s ensemble; another ensemble's entropies live\n"
            "on their own scale, so calibrate the thresholds for it (`sotif evaluate calibrate`) before relying on "
            "them."),
    ]
    return doc.markdown(blocks)
