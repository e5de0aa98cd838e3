"""Re-export an ensemble's members with the current model code, keeping their weights.

The exported graph runs `model.PatchNet.forward` as written, so a faster but equal forward
(see the notes in ``model.py``) reaches the shipped ensemble only through a new export. This
reads every member's weights back from its graph (`export.load_member`), exports it again
(`export.export_member`, the same metadata), checks the new graph against the old one on the
parity batch, rewrites the parity file's reference logits with the torch model's, and
records the re-export in the folder's ``card.json`` (its weights and ``model_version`` stay).

    python training/reexport.py                      # the shipped ensemble, in place
    python training/reexport.py --models DIR --parity FILE --out DIR2
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import export  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: Largest difference of logits allowed between a member's old and new graph.
TOLERANCE = 1e-4


def reexport(models_dir, out_dir, parity_path=None, *, log=print):
    """Re-export every ``*.onnx`` of ``models_dir`` into ``out_dir`` (may be the same folder).

    Returns the largest logit difference, old graph against new, over the parity batch.
    """
    models_dir, out_dir = Path(models_dir), Path(out_dir)
    paths = sorted(models_dir.glob("*.onnx"))
    if not paths:
        raise FileNotFoundError(f"no *.onnx members in {models_dir}")
    parity = dict(np.load(parity_path)) if parity_path is not None else None
    if parity is None:
        rng = np.random.default_rng(0)
        parity = {"feats": rng.normal(size=(2, 96, 7)).astype(np.float32),
                  "knn": rng.integers(0, 96, size=(2, 96, 32)).astype(np.int64),
                  "mask": np.ones((2, 96), dtype=np.float32)}
    feats, knn, mask = parity["feats"], parity["knn"], parity["mask"]
    valid = mask > 0
    out_dir.mkdir(parents=True, exist_ok=True)
    worst = 0.0
    with tempfile.TemporaryDirectory() as scratch:
        for path in paths:
            model, meta = export.load_member(path)
            new = Path(scratch) / path.name
            keep = {key: value for key, value in meta.items() if key not in ("k", "width", "depth", "max_points")}
            export.export_member(model, new, max_points=int(meta["max_points"]), metadata=keep)
            old_logits = export.onnx_logits(path, feats, knn, mask)
            new_logits = export.onnx_logits(new, feats, knn, mask)
            difference = float(np.abs(old_logits - new_logits)[valid].max())
            if not difference <= TOLERANCE:
                raise RuntimeError(f"{path.name}: the new graph's logits differ from the old one's by {difference:.2e}")
            worst = max(worst, difference)
            parity[f"logits__{path.name}"] = export.torch_logits(model, feats, knn, mask).astype(np.float32)
            log(f"{path.name}: re-exported, logits within {difference:.2e} of the old graph")
        for path in paths:
            shutil.copyfile(Path(scratch) / path.name, out_dir / path.name)
    card_path = models_dir / "card.json"
    if card_path.exists():  # the weights (and model_version) stay; the card says how they were exported
        import onnx
        import torch

        card = json.loads(card_path.read_text())
        card.setdefault("reexports", []).append({
            "tool": "training/reexport.py", "torch": torch.__version__, "onnx": onnx.__version__,
            "opset": export.OPSET, "max_logit_difference": worst,
        })
        (out_dir / "card.json").write_text(json.dumps(card, indent=1) + "\n")
    if parity_path is not None:
        np.savez_compressed(parity_path, **parity)
    return worst


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=Path, default=ROOT / "python" / "dipole_rs" / "models")
    ap.add_argument("--out", type=Path, default=None, help="where to write the members (default: in place)")
    ap.add_argument("--parity", type=Path, default=ROOT / "tests" / "data" / "network_parity.npz",
                    help="parity batch to check on and rewrite ('' for none)")
    args = ap.parse_args(argv)
    parity = args.parity if args.parity and str(args.parity) else None
    worst = reexport(args.models, args.out or args.models, parity)
    print(f"done: largest logit difference, old against new graph, {worst:.2e}")


if __name__ == "__main__":
    main()
