"""`sweepteam maps`: list the built-in and shipped real maps, draw them, or draw one map file.

Bad input (an unknown map, a bad --cell-size, --map without --render) is a `ScenarioError`: the
CLI prints its one line and exits 2.
"""

from __future__ import annotations

import argparse
import json

from deploy.scenario import ScenarioError


def run_maps(args: argparse.Namespace) -> int:
    from sim_world.maps import describe_builtin_maps, describe_real_maps, load_map

    if args.map is not None or args.cell_size is not None:
        return render_one_map(args)
    if args.format != "png" and args.render is None:
        raise ScenarioError("maps: --format goes with --render DIR")
    maps = describe_builtin_maps()
    if args.json:
        print(json.dumps(maps, separators=(",", ":")))
    else:
        print(f"{'name':<10} {'size':>9} {'free cells':>10}  description")
        for m in maps:
            size = f"{m['rows']:>4}x{m['cols']:<4}"
            print(f"{m['name']:<10} {size} {m['free_cells']:>10}  {m['description']}")
        print("\nreal maps (files shipped with sweepteam; --map NAME, --cell-size for ROS maps):")
        for m in describe_real_maps():
            size = f"{m['rows']:>4}x{m['cols']:<4}"
            print(f"{m['name']:<16} {size} {m['free_cells']:>7}  {m['description']}")
    if args.render is not None:
        from sim_world.render import render_map

        args.render.mkdir(parents=True, exist_ok=True)
        for m in maps:
            picture = args.render / f"{m['name']}.{args.format}"
            render_map(picture, load_map(m["name"]).free, title=m["name"])
    return 0


def render_one_map(args: argparse.Namespace) -> int:
    """`maps --render OUT --map FILE [--cell-size M]`: OUT/<name>.<format> of a user's map."""
    from sim_world.maps import MapError, load_map
    from sim_world.render import render_map

    if args.render is None or args.map is None:
        raise ScenarioError("maps: --map and --cell-size go with --render DIR")
    try:
        grid = load_map(args.map, cell_size_m=args.cell_size)
    except MapError as err:
        raise ScenarioError(str(err)) from None
    args.render.mkdir(parents=True, exist_ok=True)
    out = args.render / f"{grid.name}.{args.format}"
    scale = "" if grid.cell_size_m is None else f", {grid.cell_size_m:g} m cells"
    title = f"{grid.name}: {grid.rows}x{grid.cols}{scale}, {grid.free_cells} free cells"
    render_map(out, grid.free, unknown=grid.unknown, title=title)
    print(f"{title} -> {out}")
    return 0
