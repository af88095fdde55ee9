"""Consistent 2D semantic masks on synthetic rooms: raw R_rgb vs R* vs propagated, 2D and 3D.

Per scene (``tasks.synthetic``, seeds 100-104 by default, 60 frames at 320x240 and 6 fps, i.e.
the 10 s / ~3 m walk that a 300-frame 30 fps sequence covers; ``--fps 30`` gives 2 s in which
the 12 keyframes see nearly the same view), ground-truth poses, keyframes every 5th frame:

* R_rgb: the ``simulated`` segmenter (``tasks.segmentation.segmenter_sim``, its fixed default strength 0.5
  unless swept); R_d: ``segment_depth`` with ``normal_smoothing_px=3`` (the default; 0 keeps only
  ~11 % of the pixels on the synthetic Kinect-like depth at 320x240: normals too noisy);
  R* = ``filter_segmentation``;
* propagated masks (``tasks.segmentation.semantic_map``): "paper" = ``PropagationParams.paper()`` (the
  paper's rules as written, masks on R*), "online" = the defaults, each keyframe as the map stood
  after it, "final" = the defaults with ``final_pass=True`` (every keyframe relabelled by the
  final map);
* 2D: ScanNet-rule mIoU pooled over all keyframes (``tasks.metrics.masks``), coverage, pixel
  accuracy, cross-view consistency and label switches per instance;
* 3D: a TSDF mesh of all frames (``tasks.mapping.tsdf_mesh``, 2 cm) labelled by ``tasks.segmentation.label_fusion``
  (vote counting; Bayes votes beside it) from each set of masks, transferred to the ground-truth vertices (nearest within
  5 cm; none = unlabelled = error), ScanNet-rule 3D mIoU; 3D instance AP50 / AP25 where the masks
  carry map object ids; 3D scores only on the ground-truth vertices a keyframe saw (60 frames
  cover part of each room); "oracle" = the ground-truth 2D labels through the same fusion;
* the time per keyframe of each step (per frame for the TSDF; 2 shared cores: indicative only),
  and a sweep over the simulator's strength printed as tables (2D mIoU / consistency of every
  mask set; 3D label-fusion mIoU from raw, filtered and final masks) and plotted to ``--plot``.

Run from the repository root:
    .venv/bin/python benchmarks/masks.py --plot /tmp/masks_strength.png
    .venv/bin/python benchmarks/masks.py --fps 30 --strengths 0.5     # the 2-second variant
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from tasks.segmentation import label_fusion as lf  # noqa: E402
from tasks.segmentation.geometric_segmentation import GeometricSegParams, segment_depth  # noqa: E402
from tasks.metrics.mask_agreement import agreement_scores  # noqa: E402
from tasks.metrics.mesh import observed_mask  # noqa: E402
from tasks.metrics.masks import ConsistencyParams, ConsistencyTracker, MaskScorer, PredictedInstance, instance_ap  # noqa: E402
from tasks.segmentation.segmenter_sim import DEFAULT_STRENGTH, SimulatedParams, SimulatedSegmenter  # noqa: E402
from tasks.segmentation.segmenter_sim import VERSION as SIM_VERSION  # noqa: E402
from tasks.segmentation.segmenter_interface import from_ground_truth  # noqa: E402
from tasks.segmentation.segmenters import filter_segmentation  # noqa: E402
from tasks.segmentation.semantic_map import propagate  # noqa: E402
from tasks.segmentation.semantic_objects import PropagationParams  # noqa: E402
from tasks.metrics.semantic import confusion_matrix, miou, sum_confusions  # noqa: E402
from tasks.synthetic import SyntheticConfig, open_synthetic_sequence  # noqa: E402
from tasks.mapping.tsdf_mesh import TSDFParams, fuse_tsdf  # noqa: E402

GEO = GeometricSegParams(normal_smoothing_px=3)
METHODS = ("raw", "filtered", "paper", "online", "final")
CURVE_3D = ("raw", "filtered", "final")  # the strength sweep's 3D columns
ALL = ("oracle",) + METHODS


class Timer:
    def __init__(self):
        self.total = defaultdict(float)
        self.count = defaultdict(int)

    def run(self, name, fn, *args, n=1, **kw):
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        self.total[name] += time.perf_counter() - t0
        self.count[name] += n
        return out

    def ms(self, name):
        return 1e3 * self.total[name] / max(self.count[name], 1)


def load_scene(seed, args, timer):
    """Keyframes (index, labels, instances, depth, pose, R_d), the camera, the TSDF mesh, the GT."""
    cfg = SyntheticConfig(seed=seed, num_frames=args.frames, width=args.width, height=args.height, fps=args.fps)
    seq = open_synthetic_sequence(cfg)
    cam = seq.color_camera
    kfs, frames = [], []
    for i in range(len(seq)):
        f = seq[i]
        frames.append((f.pose, f.color, f.depth))
        if i % args.every == 0:
            dseg = timer.run("R_d segment_depth", segment_depth, f.depth, cam, GEO)
            kfs.append((i, f.labels, f.instances, f.depth, f.pose, dseg))
    if args.no_3d or args.profile:  # 2D only: no mesh
        return dict(seed=seed, cam=cam, kfs=kfs, mesh=None, gt=None, obs=None)
    mesh = timer.run("TSDF fuse + mesh (per frame)", fuse_tsdf, frames, cam, TSDFParams(voxel_size=0.02), n=len(frames)).mesh
    gt = seq.ground_truth()
    # 3D scores on the ground-truth vertices some keyframe saw: the 60 frames cover part of the room
    obs = observed_mask(gt.vertices, [k[4] for k in kfs], (k[3] for k in kfs), cam, 0.05)
    return dict(seed=seed, cam=cam, kfs=kfs, mesh=mesh, gt=gt, obs=obs)


def coco_label_space():
    """The NYU40 ids a COCO-80 detector can give through tasks/segmentation/data/coco_to_nyu40.csv (8 of the
    20 benchmark classes: no wall, floor, cabinet, window, curtain, ...)."""
    from tasks.segmentation.segmenter_model import read_class_map

    ids = np.unique(read_class_map())
    return ids[ids > 0]


def keep_classes(seg, allowed):
    """``seg`` with the detections of other classes removed (their pixels unlabelled), as a
    detector with a smaller label space gives it."""
    import dataclasses

    drop = ~np.isin(np.asarray(seg.classes), allowed)
    drop[0] = False
    inst = np.where(drop[seg.instance_map], 0, seg.instance_map).astype(seg.instance_map.dtype)
    return dataclasses.replace(seg, instance_map=inst, probability_map=np.where(inst > 0, seg.probability_map, 0).astype(np.float32))


def evaluate(scenes, strength, timer, with_3d=True, fusion_modes=("count",), methods=METHODS,
             prop: PropagationParams = PropagationParams(), methods_3d=None, label_space=None):
    """Scores of ``methods`` at one strength: {method: {metric: value}}; 3D for ``methods_3d``
    (default: all of ``methods``)."""
    methods_3d = methods if methods_3d is None else methods_3d
    sc = {m: MaskScorer() for m in methods}
    ct = {m: ConsistencyTracker() for m in methods}
    conf3d = defaultdict(list)
    agree = defaultdict(list)  # method -> per scene (agreeing pairs, pairs)
    ap_scenes = defaultdict(list)
    sim = SimulatedSegmenter(SimulatedParams(seed=0, strength=strength))
    for s in scenes:
        cam, kfs = s["cam"], s["kfs"]
        raws, filts, oracles = [], [], []
        for i, lab, ins, dep, pose, dseg in kfs:
            oracle = from_ground_truth(lab, ins)  # the simulator's input; GT stays out of the map
            oracles.append(oracle)
            r = timer.run("R_rgb simulated", sim.corrupt, oracle, dep, i).stripped()
            r = r if label_space is None else keep_classes(r, label_space)
            raws.append(r)
            filts.append(timer.run("R* filter", filter_segmentation, r, dseg))
        ins_ = [(f, k[3], k[4], r, k[5]) for f, k, r in zip(filts, kfs, raws)]
        outs = {
            "paper": timer.run("map paper rules", lambda: list(propagate(ins_, cam, PropagationParams.paper())), n=len(kfs)),
            "online": timer.run("map online", lambda: list(propagate(ins_, cam, prop)), n=len(kfs)),
            "final": timer.run("map online + final pass", lambda: list(propagate(ins_, cam, prop, final_pass=True)), n=len(kfs)),
        }
        preds = {"oracle": [(o.label_map(), o.probability_map, None) for o in oracles],
                 "raw": [(r.label_map(), r.probability_map, None) for r in raws],
                 "filtered": [(f.label_map(), f.probability_map, None) for f in filts]}
        for k, o in outs.items():
            preds[k] = [(m.labels, m.probability, m.instances) for m in o]
        for m in methods:
            for (lab_map, _, _), k in zip(preds[m], kfs):
                sc[m].add(k[1], lab_map)
                ct[m].add(k[1], k[2], lab_map, scene=s["seed"])
        if not with_3d:
            continue
        gt, V, obs = s["gt"], s["mesh"].vertices, s["obs"]
        # the ground-truth-free consistency (what a run reports on real frames), beside the GT one
        views = ((k[3], k[4], {m: preds[m][j][0] for m in methods}) for j, k in enumerate(kfs))
        for m, a in agreement_scores(V, views, cam).items():
            agree[m].append((a.agreement * a.pairs, a.pairs) if a.pairs else (0.0, 0))
        for m in methods_3d:
            for mode in fusion_modes:
                fp = lf.FusionParams(mode=mode)
                kf_iter = ((lm, pm, im, k[3], k[4]) for (lm, pm, im), k in zip(preds[m], kfs))
                fused = timer.run(f"label fusion ({mode})", lf.fuse_labels, V, kf_iter, cam, fp, n=len(kfs))
                on_gt = lf.transfer_to_vertices(V, fused.labels, gt.vertices, 0.05)
                conf3d[(m, mode)].append(confusion_matrix(gt.vertex_labels[obs], on_gt[obs]))
                if m in ("online", "final") and mode == fusion_modes[0]:
                    gi = lf.transfer_to_vertices(V, fused.instances, gt.vertices[obs], 0.05)
                    pi = [PredictedInstance(gi == iid, lab, score) for iid, (lab, score, _) in fused.instance_table.items()]
                    ap_scenes[m].append((gt.vertex_labels[obs], gt.vertex_instances[obs], pi))
    res = {}
    for m in methods:
        r = sc[m].scores()
        c = ct[m].result()
        r.update(consistency=c.consistency, switches=c.mean_switches, instances=c.num_instances)
        if agree.get(m):
            pairs = sum(n for _, n in agree[m])
            r["agreement"] = sum(a for a, _ in agree[m]) / pairs if pairs else None
        for mode in fusion_modes:
            if conf3d.get((m, mode)):
                r[f"miou3d_{mode}"] = miou(sum_confusions(conf3d[(m, mode)]))
        if ap_scenes.get(m):
            a = instance_ap(ap_scenes[m])
            r.update(ap50=a["ap50"], ap25=a["ap25"])
        res[m] = r
    return res


def profile_inconsistency(scenes, strength, methods=("online", "final"), prop: PropagationParams = PropagationParams()):
    """Where the inconsistency left after propagation comes from. Observations as
    ``ConsistencyTracker`` counts them (a benchmark-class GT instance covering >= 200 px of a
    keyframe, >= half of them labelled; label = majority); an observation disagrees when its label
    is not its instance's overall one. Returned per method: rows (class, q, factor, disagrees,
    overall label right, instance key) of the instances with >= 2 observations, q = the partial-view
    score of the instance's oracle mask in that keyframe (``tasks.segmentation.view_quality``)."""
    from tasks.segmentation.labels import SCANNET20_IDS
    from tasks.segmentation.view_quality import partial_view_scores

    P = ConsistencyParams()
    sim = SimulatedSegmenter(SimulatedParams(seed=0, strength=strength))
    obs = {m: defaultdict(list) for m in methods}  # key -> [(class, q, factor, votes)]
    for s in scenes:
        cam, kfs = s["cam"], s["kfs"]
        oracles = [from_ground_truth(k[1], k[2]) for k in kfs]
        raws = [sim.corrupt(o, k[3], k[0]).stripped() for o, k in zip(oracles, kfs)]
        ins_ = [(filter_segmentation(r, k[5]), k[3], k[4], r, k[5]) for r, k in zip(raws, kfs)]
        outs = {"online": list(propagate(ins_, cam, prop)), "final": list(propagate(ins_, cam, prop, final_pass=True))}
        for k, (o, kf) in enumerate(zip(oracles, kfs)):
            pv = partial_view_scores(o.instance_map, kf[3])
            factors = np.stack([pv["cut"], pv["occlusion"], pv["far"], pv["small"]], axis=1)
            for det in range(1, o.num_instances + 1):
                gid, cls = int(o.source_ids[det]), int(o.classes[det])
                m_ = kf[2] == gid
                if m_.sum() < P.min_pixels or cls not in SCANNET20_IDS:
                    continue
                for meth in methods:
                    lab = outs[meth][k].labels[m_].astype(np.int64)
                    lab = lab[lab > 0]
                    if lab.size < P.min_labelled_share * m_.sum():
                        continue
                    fac = ("cut", "occluded", "far", "small")[int(np.argmax(factors[det]))] if pv["q"][det] > 0 else "full"
                    obs[meth][(s["seed"], gid)].append((cls, float(pv["q"][det]), fac, np.bincount(lab, minlength=41)))
    rows = {}
    for meth in methods:
        out = []
        for key, o in obs[meth].items():
            if len(o) < 2:
                continue
            overall = int(np.sum([v for *_, v in o], axis=0).argmax())
            for cls, q, fac, v in o:
                out.append((cls, q, fac, int(v.argmax()) != overall, overall == cls, key, int(v.argmax()), overall))
        rows[meth] = out
    return rows


def print_profile(rows):
    from tasks.segmentation.labels import NYU40_NAMES

    for meth, r in rows.items():
        keys = sorted({x[5] for x in r})
        per_inst = {k: [x for x in r if x[5] == k] for k in keys}
        cons = {k: 1 - np.mean([x[3] for x in v]) for k, v in per_inst.items()}
        n = len(keys)
        print(f"\n{meth}: {n} instances, {len(r)} observations, consistency {100 * np.mean(list(cons.values())):.1f} %; "
              "lost points = share of 1 - consistency owed to the row")
        print(f"  {'GT class':<16}{'inst':>5}{'obs':>6}{'disagree':>9}{'lost pts':>9}{'overall wrong':>14}")
        classes = sorted({x[0] for x in r}, key=lambda c: -sum(1 - cons[k] for k in keys if per_inst[k][0][0] == c))
        for c in classes:
            ks = [k for k in keys if per_inst[k][0][0] == c]
            o = [x for k in ks for x in per_inst[k]]
            lost = 100 * sum(1 - cons[k] for k in ks) / n
            wrong = sum(not per_inst[k][0][4] for k in ks)
            print(f"  {NYU40_NAMES[c]:<16}{len(ks):>5}{len(o):>6}{100 * np.mean([x[3] for x in o]):>8.1f}%{lost:>9.2f}{wrong:>10d} inst")
        print(f"  {'view':<16}{'obs':>11}{'disagree':>9}")
        for lo, hi in ((0, 1e-9), (1e-9, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 1.01)):
            o = [x for x in r if lo <= x[1] < hi]
            name = "q = 0 (full)" if hi < 1e-6 else f"q in [{lo:.2f}, {min(hi, 1):.2f})"
            if o:
                print(f"  {name:<16}{len(o):>11}{100 * np.mean([x[3] for x in o]):>8.1f}%")
        for fac in ("cut", "occluded", "far", "small"):
            o = [x for x in r if x[2] == fac and x[1] >= 0.25]
            if o:
                print(f"  {'q>=.25, ' + fac:<16}{len(o):>11}{100 * np.mean([x[3] for x in o]):>8.1f}%")
        wrong = [x for x in r if not x[4]]
        print(f"  observations of instances whose overall label is wrong: {len(wrong)} "
              f"({100 * np.mean([x[3] for x in wrong]) if wrong else 0:.1f} % disagree)")
        pairs = defaultdict(int)
        for x in r:
            if x[3]:
                pairs[(x[0], x[7], x[6])] += 1
        top = sorted(pairs.items(), key=lambda kv: -kv[1])[:8]
        print("  disagreeing observations, GT class: overall label -> observed label (count): "
              + ", ".join(f"{NYU40_NAMES[g]}: {NYU40_NAMES[a]} -> {NYU40_NAMES[b]} ({n})" for (g, a, b), n in top))


def propagation_params(overrides) -> PropagationParams:
    """``PropagationParams`` with FIELD=VALUE overrides, each value cast to its field's default type."""
    import dataclasses

    kw = {}
    defaults = PropagationParams()
    for o in overrides:
        k, _, v = o.partition("=")
        if k not in {f.name for f in dataclasses.fields(PropagationParams)}:
            raise SystemExit(f"--set {o}: PropagationParams has no field {k!r}")
        cur = getattr(defaults, k)
        kw[k] = (v.lower() in ("1", "true", "yes")) if isinstance(cur, bool) else type(cur)(v)
    return dataclasses.replace(defaults, **kw)


def fmt(x, pct=True):
    if x is None or (isinstance(x, float) and np.isnan(x)):
        return "-"
    return f"{100 * x:.1f}" if pct else f"{x:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102, 103, 104])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--fps", type=float, default=6.0)
    ap.add_argument("--every", type=int, default=5, help="keyframe every n-th frame")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--strengths", type=float, nargs="+", default=[0.0, 0.25, 0.5, 0.75, 1.0])
    ap.add_argument("--plot", type=str, default="", help="PNG path of the strength curve")
    ap.add_argument("--no-3d", action="store_true", help="skip the mesh, label fusion and 3D scores")
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="PropagationParams overrides for the online / final masks, e.g. view_discount=1.5")
    ap.add_argument("--coco", action="store_true",
                    help="the simulated detector keeps only the classes a COCO-80 model can give (no wall, floor, ...)")
    ap.add_argument("--profile", action="store_true",
                    help="only: where the inconsistency of the propagated masks comes from (class, view) at the default strength")
    args = ap.parse_args()

    timer = Timer()
    t0 = time.perf_counter()
    scenes = [load_scene(s, args, timer) for s in args.seeds]
    nkf = sum(len(s["kfs"]) for s in scenes)
    print(f"{len(scenes)} synthetic scenes (seeds {args.seeds}), {args.frames} frames {args.width}x{args.height} "
          f"at {args.fps:g} fps, keyframes every {args.every}th ({nkf} in all), ground-truth poses; "
          f"simulated segmenter v{SIM_VERSION}; scenes rendered + meshed in {time.perf_counter() - t0:.0f} s")

    default = DEFAULT_STRENGTH
    prop = propagation_params(args.set)
    if args.set:
        print(f"propagation overrides: {args.set}")
    if args.profile:
        print_profile(profile_inconsistency(scenes, default, prop=prop))
        print(f"total {time.perf_counter() - t0:.0f} s")
        return
    with_3d = not args.no_3d
    space = coco_label_space() if args.coco else None
    if args.coco:
        print(f"COCO label space: the simulated detections keep NYU40 ids {space.tolist()}")
    res = evaluate(scenes, default, timer, with_3d, fusion_modes=("count", "bayes") if with_3d else (), methods=ALL, prop=prop,
                   label_space=space)
    print(f"\nAt the default strength {default} (2D pooled over {nkf} keyframes; %):")
    head = f"{'masks':<10}{'mIoU':>7}{'cover':>7}{'pixAcc':>7}{'consist':>8}{'switch':>7}{'inst':>5}"
    if with_3d:
        head += f"{'3D mIoU':>8}{'(bayes)':>8}{'AP50':>6}{'AP25':>6}{'agree':>7}"
    print(head)
    for m in ALL:
        r = res[m]
        line = (f"{m:<10}{fmt(r['miou']):>7}{fmt(r['coverage']):>7}{fmt(r['overall_accuracy']):>7}"
                f"{fmt(r['consistency']):>8}{fmt(r['switches'], False):>7}{r['instances']:>5}")
        if with_3d:
            line += (f"{fmt(r.get('miou3d_count')):>8}{fmt(r.get('miou3d_bayes')):>8}"
                     f"{fmt(r.get('ap50')):>6}{fmt(r.get('ap25')):>6}{fmt(r.get('agreement')):>7}")
        print(line)
    gain = {m: 100 * (res[m]["miou"] - res["raw"]["miou"]) for m in ("online", "final")}
    print(f"target: propagated - raw >= +10.0 2D mIoU points and consistency >= 95.0: "
          f"online {gain['online']:+.1f} / {fmt(res['online']['consistency'])}, "
          f"final {gain['final']:+.1f} / {fmt(res['final']['consistency'])}")

    print("\nTime per keyframe (ms; 2 shared cores, indicative):")
    for name in sorted(timer.total):
        print(f"  {name:<28}{timer.ms(name):>8.1f}")

    curve = {}
    for s in args.strengths:  # 3D from raw, filtered and the final propagated masks only (vote counting)
        curve[s] = res if s == default else evaluate(scenes, s, Timer(), with_3d=with_3d, methods=METHODS, prop=prop,
                                                        fusion_modes=("count",) if with_3d else (), methods_3d=CURVE_3D,
                                                        label_space=space)
    print("\nStrength sweep (2D mIoU % / GT consistency % / ground-truth-free agreement %):")
    print(f"{'strength':<9}" + "".join(f"{m:>22}" for m in METHODS))
    for s, r in curve.items():
        print(f"{s:<9.2f}" + "".join(f"{fmt(r[m]['miou']):>8}/{fmt(r[m]['consistency']):>6}/{fmt(r[m].get('agreement')):>6}"
                                     for m in METHODS))  # fmt: skip
    if with_3d:
        print("\nStrength sweep, 3D label-fusion mIoU % (vote counting, observed GT vertices):")
        print(f"{'strength':<9}" + "".join(f"{m:>10}" for m in CURVE_3D))
        for s, r in curve.items():
            print(f"{s:<9.2f}" + "".join(f"{fmt(r[m].get('miou3d_count')):>10}" for m in CURVE_3D))
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 3 if with_3d else 2, figsize=(15 if with_3d else 10, 4))
        xs = list(curve)
        for m in METHODS:
            axes[0].plot(xs, [100 * curve[s][m]["miou"] for s in xs], marker="o", label=m)
            line = axes[1].plot(xs, [100 * curve[s][m]["consistency"] for s in xs], marker="o", label=m)[0]
            if with_3d:  # dashed: the ground-truth-free agreement of the same masks
                axes[1].plot(xs, [100 * (curve[s][m].get("agreement") or np.nan) for s in xs], ls="--", color=line.get_color())
        axes[0].set(xlabel="simulator strength", ylabel="2D mIoU (%)", title="2D mIoU (ScanNet rules)")
        axes[1].set(xlabel="simulator strength", ylabel="consistency (%)",
                    title="cross-view consistency (solid: GT, dashed: GT-free agreement)")
        if with_3d:
            for m in CURVE_3D:
                axes[2].plot(xs, [100 * curve[s][m]["miou3d_count"] for s in xs], marker="o", label=m)
            axes[2].set(xlabel="simulator strength", ylabel="3D mIoU (%)", title="label fusion, observed GT vertices")
            axes[2].legend()
        axes[0].legend()
        fig.tight_layout()
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=100)
        print(f"plot -> {args.plot}")
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
