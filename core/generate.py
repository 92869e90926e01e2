"""Generate a system spec, or check one, and print its stability report (Proposition 1).

Examples::

    python -m core.generate --sensors 10 --channels 5 --seed 0 -o sys.json
    python -m core.generate -N 10 -M 5 --channels-preset transition -o hard.json
    python -m core.generate --check sys.json
    python -m core.generate --check sys.json --json     # the report as JSON

Exit status: 0 on success (whatever the verdict, which is printed), 1 with a one-line
``error: ...`` on stderr when the spec is invalid or unreadable or no system could be drawn,
2 for bad command-line usage (argparse).
"""

from __future__ import annotations

import argparse
import sys

from core.cli import user_errors
from core.spec import GAIN_LEVEL_PRESETS, Radio, SystemSpec, generate
from core.stability import DEFAULT_TOLERANCE, format_report, stability_report


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m core.generate",
        description="Draw a random remote estimation system that meets the sufficient "
                    "stability condition (paper's Table II defaults), or check a spec file.")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--check", metavar="SPEC", help="validate SPEC and print its report")
    mode.add_argument("--sensors", "-N", type=int, help="number of sensors N")
    p.add_argument("--channels", "-M", type=int,
                   help="number of channels M (with --sensors; the channel family is "
                        "--channels-preset)")
    p.add_argument("--channels-preset", choices=sorted(GAIN_LEVEL_PRESETS), default="paper",
                   help="channel family (gain levels) to draw from, DESIGN 'Channel families': "
                        "paper = Table II's 1e-8 ... 1e-1 (default), transition = 8 levels "
                        "over [1e-8, 1e-7]. Not --channels, which is already M")
    p.add_argument("--seed", type=int, default=0, help="RNG seed (default 0)")
    p.add_argument("-o", "--output", help="where to write the generated spec (JSON)")
    p.add_argument("--rho-min", type=float, default=1.0, help="lowest spectral radius of A")
    p.add_argument("--rho-max", type=float, default=1.3, help="highest spectral radius of A")
    p.add_argument("--state-dim", type=int, default=2, help="plant state dimension l")
    p.add_argument("--p-max-dbm", type=float, default=23.0, help="power budget, dBm")
    p.add_argument("--max-tries", type=int, default=1000,
                   help="give up after this many unstable draws")
    p.add_argument("--tol", type=float, default=DEFAULT_TOLERANCE,
                   help="neglect channel states with psi <= TOL when computing lambda_n")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns 0, or exits with one ``error:`` line (:func:`core.cli.user_errors`)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.check is None and (args.channels is None or args.output is None):
        parser.error("--sensors needs --channels and -o/--output")
    with user_errors(args.check):
        if args.check is not None:
            spec = SystemSpec.load(args.check)
        else:
            spec = generate(args.sensors, args.channels, args.seed,
                            gain_levels=args.channels_preset,
                            radio=Radio(p_max_dbm=args.p_max_dbm),
                            rho_range=(args.rho_min, args.rho_max), state_dim=args.state_dim,
                            max_tries=args.max_tries)
            spec.save(args.output)
        report = stability_report(spec, tol=args.tol)
    if args.json:
        print(report.model_dump_json(indent=2))
    else:
        if args.check is None:
            print(f"wrote {args.output} (seed {args.seed})")
        print(format_report(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
