"""The demo's inventory, from its run report and outputs: every stage of the manifest ran
(or was cached), nothing was quarantined or failed, and every artifact kind is there.

    python3 scripts/check_run.py BUILD_DIR STAGE...
"""

import json
import sys
from pathlib import Path


def main() -> None:
    build, stages = Path(sys.argv[1]), sys.argv[2:]
    r = json.loads((build / "reports/last-run.json").read_text())
    fail = []
    if r["quarantined"]:
        fail.append(f"quarantined: {r['quarantined']}")
    if r["failures"]:
        fail.append(f"failures: {r['failures']}")
    seen = {s["stage"]: s for s in r["stages"]}
    for s in stages:
        if s not in seen:
            fail.append(f"stage {s} is not in the run report")
        elif seen[s]["tasks"] == 0 or seen[s]["ran"] + seen[s]["cached"] != seen[s]["tasks"]:
            fail.append(f"stage {s}: {seen[s]}")
        if not (build / "out" / s).exists():
            fail.append(f"no outputs of {s} under {build / 'out'}")
    ckpt = build / "out/train/checkpoint"
    if "train" in stages:
        for f in ("model.safetensors", "config.json", "normalization.json", "train_log.json"):
            if not (ckpt / f).is_file():
                fail.append(f"checkpoint lacks {f}")
        cfg = json.loads((ckpt / "config.json").read_text())
        if cfg.get("schema") != "hp.policy/1":
            fail.append(f"checkpoint schema {cfg.get('schema')}")
    if fail:
        print("check_run: FAIL:\n  " + "\n  ".join(fail))
        sys.exit(1)
    print(f"check_run: ok: {len(stages)} stages, no quarantines or failures")


if __name__ == "__main__":
    main()
