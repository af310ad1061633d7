"""``i2j backtest``: a recipe (preset) on the rolling-origin backtest, beside the 3-NN baseline."""

from __future__ import annotations

import argparse
import sys

from i2j.cli.common import add_command


def register(sub) -> None:
    from i2j.learn.presets import PRESETS  # the table alone: no torch

    p = add_command(sub, "backtest", backtest, "a recipe on the rolling-origin backtest, beside the 3-NN baseline")
    p.add_argument("--data", required=True, help="data-set folder, samples in time order (e.g. the real photographs)")
    p.add_argument("--origins", default="500,600,700", help="comma list of origins (0-based sample indices)")
    p.add_argument("--preset", "--recipe", dest="preset", default="knn", choices=list(PRESETS),
                   help="the recipe: a preset of 'i2j train' (default knn; baseline is the 3-NN bar itself)")
    p.add_argument("--init", metavar="CKPT", help="a network recipe's trainings start from this checkpoint's weights "
                                                  "(e.g. pre-trained on the simulated rig; 'i2j train --init')")
    p.add_argument("--window", type=int, help="a network recipe trains on the newest N samples before each origin "
                                              "(0: all; default: the preset's)")
    p.add_argument("--pretrain", type=int, metavar="EPOCHS", help="a network recipe first trains this many epochs on "
                   "every sample before the origin in its window's label range, then its window from those weights "
                   "(0: off; default: the preset's)")
    p.add_argument("--start", type=int, default=0, help="train only on samples from this index on (e.g. the first "
                                                        "photograph of the rig's current set-up; default 0)")
    p.add_argument("--adapt", type=int, default=0, help="adapt on the first N frames after each origin, score the rest")
    p.add_argument("--horizon", type=int, default=100, help="frames after each origin (default 100)")
    p.add_argument("--perturb", help="also read the test blocks under the paper's perturbations: 'all' or a comma list")
    p.add_argument("--draws", type=int, default=1, help="with --perturb: read each test sample under this many random "
                                                       "draws of each perturbation (an occluder's place, the noise), "
                                                       "pooled (default 1: i2j evaluate --perturb's draw)")
    p.add_argument("--report", help="folder for backtest.md, backtest.json and backtest.png")
    p.add_argument("--workdir", help="where a network recipe's checkpoints go (default: a temporary folder)")
    p.add_argument("--seeds", help="a network recipe trained with each of these seeds (comma list, e.g. 0,1,2): "
                                   "the figures are their mean, each seed's MAE beside it (default: the preset's seed)")
    p.add_argument("--members", type=int, help="networks of an ensemble preset (e.g. ccr-real), over the preset's "
                                               "(its model_options' members; 'i2j train --members')")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads of a network recipe (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _origins(text: str) -> list[int]:
    from i2j.errors import EvaluationError

    try:
        return [int(o) for o in text.split(",") if o.strip()]
    except ValueError:
        raise EvaluationError(f"--origins {text!r} is not a comma list of sample indices (e.g. 500,600,700)") from None


def _seeds(args) -> list[int] | None:
    """``--seeds`` as ints (None: not given); refused for a recipe without training seeds."""
    from i2j.errors import EvaluationError
    from i2j.learn.presets import PRESETS

    if not getattr(args, "seeds", None):
        return None
    try:
        seeds = [int(x) for x in args.seeds.split(",") if x.strip()]
    except ValueError:
        raise EvaluationError(f"--seeds {args.seeds!r} is not a comma list of integers (e.g. 0,1,2)") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise EvaluationError(f"--seeds {args.seeds!r}: give one or more different integers ≥ 0 (e.g. 0,1,2)")
    if PRESETS[args.preset].get("arch") == "knn":
        raise EvaluationError(f"--seeds: preset {args.preset!r} is a nearest-neighbour reader, the same for any seed; "
                              "give --seeds to a network preset")
    return seeds


def _members(args) -> dict:
    """``--members`` as a training override (``{}``: not given); refused for a preset that is not an ensemble."""
    from i2j.errors import EvaluationError
    from i2j.learn.presets import PRESETS

    n = getattr(args, "members", None)
    if n is None:
        return {}
    preset = PRESETS[args.preset]
    if preset.get("arch") != "fast_ensemble":
        raise EvaluationError(f"--members: preset {args.preset!r} is not an ensemble (arch {preset.get('arch', 'fast')}); "
                              "give --members to an ensemble preset such as ccr-real")
    if n < 2:
        raise EvaluationError(f"--members {n}: an ensemble needs at least 2 networks")
    return {"model_options": {**(preset.get("model_options") or {}), "members": int(n)}}


def _recipes(args, workdir, seeds, name: str):
    """The recipe of each seed, named ``name`` and the seed (one recipe, the preset's seed, without
    ``--seeds``)."""
    from i2j.errors import EvaluationError
    from i2j.evaluate.backtest import preset_recipe

    data = {k: int(getattr(args, k)) for k in ("window", "pretrain") if getattr(args, k, None) is not None}
    if data.get("window", 0) < 0:
        raise EvaluationError(f"--window {args.window}: give a count of samples ≥ 0 (0: all before the origin)")
    if data.get("pretrain", 0) < 0:
        raise EvaluationError(f"--pretrain {args.pretrain}: give a count of epochs ≥ 0 (0: no pre-training)")
    members = _members(args)
    out = []
    for seed in seeds or [None]:
        config = {"threads": max(1, args.threads)} | members | ({} if seed is None else {"seed": seed})  # over the preset's
        try:
            out.append(preset_recipe(args.preset, workdir, init=getattr(args, "init", None), data=data, config=config,
                                     label=name if seed is None else f"{name} seed {seed}"))
        except ValueError as e:
            raise EvaluationError(f"--preset {args.preset}: {e}") from None
    return out


def _run(args, ds, origins, perturb, workdir):
    from tqdm import tqdm

    from i2j.evaluate.backtest import backtest as run, baseline, over_seeds, recipe_label

    seeds = _seeds(args)
    name = recipe_label(args.preset, getattr(args, "init", None), getattr(args, "members", None),
                        getattr(args, "pretrain", None))
    recipes = _recipes(args, workdir, seeds, name)
    bar = tqdm(total=(1 + len(recipes)) * len(origins), desc="backtest", unit="origin", file=sys.stderr,
               disable=args.no_progress)

    def tick(p):
        bar.set_postfix_str(f"origin {p['origin']}: b {p['joints'].get('b', next(iter(p['joints'].values())))['mae']:.3f}")
        bar.update(1)

    try:
        start = getattr(args, "start", 0)
        base = run(ds, baseline(), origins, args.horizon, args.adapt, start, on_origin=tick)
        if args.preset == "baseline" and not perturb:
            bar.update(len(origins))
            return base, base
        draws = getattr(args, "draws", 1)
        res = [run(ds, r, origins, args.horizon, args.adapt, start, perturb=perturb, on_origin=tick, draws=draws)
               for r in recipes]
    finally:
        bar.close()
    if seeds is None:
        return res[0], base
    combined = over_seeds(res, seeds)
    combined["recipe"] = f"{name} (mean of seeds {', '.join(map(str, seeds))})"
    return combined, base


def backtest(args: argparse.Namespace) -> dict:
    """``i2j backtest --data DIR --origins 500,600,700 [--preset NAME] [--adapt 20] [--perturb all]``."""
    import tempfile

    from i2j.errors import EvaluationError
    from i2j.evaluate.backtest import CachedImages, check_origins
    from i2j.evaluate.backtest_report import markdown, summary, write_report
    from i2j.perturb import parse_names
    from rig.dataset import Dataset

    ds = CachedImages(Dataset(args.data))
    origins = _origins(args.origins)
    try:
        check_origins(origins, len(ds), args.horizon, args.adapt)
    except ValueError as e:
        raise EvaluationError(f"--origins: {e}") from None
    if not 0 <= getattr(args, "start", 0) < min(origins):
        raise EvaluationError(f"--start {args.start}: give a sample index ≥ 0 before every origin (the first is "
                              f"{min(origins)})")
    perturb = parse_names(args.perturb) if args.perturb else []
    from i2j.evaluate.backtest import check_draws

    draws = getattr(args, "draws", 1)
    try:
        check_draws(draws, perturb)
    except ValueError as e:
        raise EvaluationError(f"--draws {draws!r}: give a whole number ≥ 1, and more than 1 only with --perturb") from None
    import torch

    torch.set_num_threads(max(1, args.threads))
    with tempfile.TemporaryDirectory() as tmp:
        res, base = _run(args, ds, origins, perturb, args.workdir or tmp)
    joints = [j for j in ("b", "a") if j in ds.joints] or list(ds.joints)
    command = ("i2j backtest --data DATA --origins " + ",".join(map(str, origins)) + f" --preset {args.preset}"
               + (f" --init {args.init}" if getattr(args, "init", None) else "")
               + (f" --window {args.window}" if getattr(args, "window", None) is not None else "")
               + (f" --pretrain {args.pretrain}" if getattr(args, "pretrain", None) is not None else "")
               + (f" --start {args.start}" if getattr(args, "start", 0) else "")
               + (f" --members {args.members}" if getattr(args, "members", None) is not None else "")
               + (f" --adapt {args.adapt}" if args.adapt else "") + (f" --perturb {args.perturb}" if perturb else "")
               + (f" --draws {draws}" if draws > 1 else "")
               + (f" --seeds {args.seeds}" if getattr(args, "seeds", None) else ""))
    s = write_report(args.report, res, base, joints, command) if args.report else summary(res, base, joints)
    if not args.json:
        print(markdown(res, base, joints, command))
        s["_printed"] = True
    return s
