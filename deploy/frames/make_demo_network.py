"""Write ``deploy/frames/demo.toml``: the network of ``rfm demo``, the example solar-system network
with the Earth-fixed frame replaced by the real ITRF93 orientation over the demo's hours.

    python deploy/frames/make_demo_network.py [--epoch 2026-06-21T10:00:00Z] [--hours-before 1 --hours-after 3]

Needs the ``[ephemeris]`` extra (the Earth orientation PCK and jplephem); the file it writes
does not: ``earth_fixed`` becomes a ``chebyshev`` motion carrying the PCK's records over the
span (whole records of about one day), relative to the ECLIPJ2000 axes of the example network's
``earth``, so the base install runs the demo on it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rfm_server.frames import ephemeris_kernels, timescales

HERE = Path(__file__).resolve().parent


def _toml(x: object) -> str:
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, (int, float)):
        return repr(x)
    if isinstance(x, str):
        return '"' + x.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(x, list):
        return "[" + ", ".join(_toml(v) for v in x) + "]"
    if isinstance(x, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in x.items()) + " }"
    raise TypeError(f"no TOML form for {type(x).__name__}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--epoch", default="2026-06-21T10:00:00Z", help="the demo's start (UTC)")
    p.add_argument("--hours-before", type=float, default=1.0)
    p.add_argument("--hours-after", type=float, default=3.0)
    p.add_argument("--out", default=str(HERE / "demo.toml"))
    a = p.parse_args()
    t = timescales.parse_time(a.epoch)
    m = ephemeris_kernels.itrf93_motion(t - 3600.0 * a.hours_before, t + 3600.0 * a.hours_after, "s",
                                        parent_axes="ecliptic")
    d = m.to_dict()
    lines = [
        "# The network of `rfm demo`: deploy/frames/solar_system.toml with the Earth-fixed frame on the real",
        "# ITRF93 orientation over the demo's hours. Written by deploy/frames/make_demo_network.py (needs the",
        "# [ephemeris] extra); reading it needs nothing but the base install.",
        "#",
        f"# earth_fixed: the Chebyshev records of the Earth orientation PCK ({d['source']}) over",
        f"# {d['span']} ({m.n_records} record(s) of {m.interval:.0f} s, {m.n_coef} coefficients per angle),",
        "# Euler angles of ITRF93 relative to ECLIPJ2000, the axes of the example network's 'earth'. A time",
        "# outside them is refused naming the span. The demo's Earth-relative vehicles start at",
        f"# {a.epoch} = {t!r} s TDB past J2000.",
        "",
        'base = "solar_system.toml"',
        "",
        "[[frames]]",
        'name = "earth_fixed"',
        'parent = "earth"',
        'length_unit = "km"',
        'time_unit = "s"',
        f"motion = {_toml(d)}",
        # no "body": the Earth is drawn once, from "earth" (a body marker here could not be placed at the
        # heliocentric vehicles' times, outside the records)
        'metadata = { role = "earth-fixed", note = "ITRF93 (Earth orientation PCK records over the demo\'s hours)", '
        f'demo_epoch_utc = {_toml(a.epoch)} }}',
        "",
    ]
    Path(a.out).write_text("\n".join(lines))
    print(f"wrote {a.out}: {m.n_records} record(s), {d['span']}")


if __name__ == "__main__":
    main()
