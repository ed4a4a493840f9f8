#!/usr/bin/env python3
"""Fits the classical detector's two forests (src/perceive/classical/, module doc) on annotated
datasets and writes the model file the detector reads (built in: src/perceive/classical/model.json).

    python3 scripts/fit_classical.py --out src/perceive/classical/model.json DATASET...

DATASET: folders in the dataset layout with gt/masks (e.g. `wheatd simulate --preset small --seed 0
--out ds0`, or real images annotated in COCO RLE). Needs scikit-learn (pip install scikit-learn)
and cargo: the samples are computed by the detector's own Rust code
(examples/classical_fit_data.rs), so the forests see exactly the features the detector computes.
Deterministic: fixed seeds, no early stopping; the same datasets give the same file.
"""
import argparse, json, os, subprocess, sys, tempfile
import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier

FORMAT = "wheat3dgs-classical/1"


def samples(mode, out, arg, datasets):
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    datasets = [os.path.abspath(d) for d in datasets]
    cmd = ["cargo", "run", "--quiet", "--release", "--example", "classical_fit_data", "--", mode, out, arg, *datasets]
    subprocess.run(cmd, check=True, cwd=repo)
    return np.load(out)


def f32_floor(t):
    """Largest float32 not above t: x <= t and x <= f32_floor(t) agree on every float32 x."""
    v = np.float32(t)
    if float(v) > t:
        v = np.nextafter(v, np.float32(-np.inf))
    return float(v)


def export(clf, n_features):
    trees = []
    for (pred,) in clf._predictors:
        nodes = pred.nodes
        trees.append({
            "feature": [-1 if n["is_leaf"] else int(n["feature_idx"]) for n in nodes],
            "threshold": [0.0 if n["is_leaf"] else f32_floor(float(n["num_threshold"])) for n in nodes],
            "left": [int(n["left"]) for n in nodes],
            "right": [int(n["right"]) for n in nodes],
            "value": [float(n["value"]) if n["is_leaf"] else 0.0 for n in nodes],
            "missing_left": [bool(n["missing_go_to_left"]) for n in nodes],
        })
    return {"n_features": n_features, "baseline": float(np.ravel(clf._baseline_prediction)[0]), "trees": trees}


def check_rows(clf, X, k=12):
    idx = np.linspace(0, len(X) - 1, k).astype(int)
    p = clf.predict_proba(X[idx].astype(np.float64))[:, 1]
    return [[float(v) for v in X[i]] + [float(q)] for i, q in zip(idx, p)]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("datasets", nargs="+")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        px = samples("pixels", os.path.join(tmp, "pixels.npy"), str(a.seed), a.datasets)
        X, y = px[:, :-1], px[:, -1] > 0.5
        print(f"pixel samples: {len(X)} ({y.mean():.3f} positive), {X.shape[1]} features", file=sys.stderr)
        pix = HistGradientBoostingClassifier(max_iter=150, max_leaf_nodes=31, learning_rate=0.1,
                                             early_stopping=False, random_state=a.seed).fit(X, y)
        model = {"format": FORMAT, "pixel": export(pix, X.shape[1]), "region": None}
        inter = os.path.join(tmp, "pixel-model.json")
        with open(inter, "w") as f:
            json.dump(model, f)
        rg = samples("regions", os.path.join(tmp, "regions.npy"), inter, a.datasets)
        R, iou = rg[:, :-1], rg[:, -1]
        ry = iou >= 0.5
        print(f"region samples: {len(R)} ({ry.mean():.3f} positive), {R.shape[1]} features", file=sys.stderr)
        reg = HistGradientBoostingClassifier(max_iter=200, max_leaf_nodes=15, learning_rate=0.05,
                                             early_stopping=False, random_state=a.seed).fit(R, ry)
        model["region"] = export(reg, R.shape[1])
        model["checks"] = {"pixel": check_rows(pix, X), "region": check_rows(reg, R)}
        model["fitted_on"] = {
            "datasets": [os.path.basename(os.path.normpath(d)) for d in a.datasets],
            "seed": a.seed, "pixel_samples": int(len(X)), "region_samples": int(len(R)),
            "sklearn": __import__("sklearn").__version__,
        }
    with open(a.out, "w") as f:
        json.dump(model, f, separators=(",", ":"))
        f.write("\n")
    print(f"wrote {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
