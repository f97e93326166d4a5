"""Command line: ``python -m selfgeom.datasets.synthetic {sample,generate} ...``.

``sample [OUT_DIR]`` regenerates the shipped sample (default ``data/sample_scene``);
``generate --preset NAME [--set key=JSON ...] OUT_DIR`` writes any config. Config fields are
not duplicated as flags: ``--set`` overrides go through ``SyntheticSceneConfig.from_dict``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from selfgeom.datasets.synthetic.config import SyntheticSceneConfig
from selfgeom.datasets.synthetic.scene import generate_sample, generate_scene, write_scene
from selfgeom.errors import SelfGeomError


def _overrides(items: Sequence[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects key=value, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value  # bare strings such as kind=outdoor
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m selfgeom.datasets.synthetic", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p_sample = sub.add_parser("sample", help="regenerate the shipped sample scene")
    p_sample.add_argument("out_dir", nargs="?", default="data/sample_scene")
    p_gen = sub.add_parser("generate", help="generate one scene")
    p_gen.add_argument("--preset", choices=sorted(SyntheticSceneConfig.PRESETS), default="demo")
    p_gen.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p_gen.add_argument("--overwrite", action="store_true")
    p_gen.add_argument("out_dir")
    args = parser.parse_args(argv)
    try:
        if args.command == "sample":
            manifest = generate_sample(args.out_dir)
        else:
            config = SyntheticSceneConfig.preset(args.preset, **_overrides(args.overrides))
            manifest = write_scene(generate_scene(config), args.out_dir, overwrite=args.overwrite)
    except SelfGeomError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"{manifest.scene_id}: {len(manifest.views)} views in {manifest.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
