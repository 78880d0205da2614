"""Print a running team's robot positions: python watch_positions.py ROUTER [NAMESPACE]"""

import sys, time, msgpack, zenoh  # noqa: E401, I001 - no sweepteam: any Zenoh client can

router, ns = sys.argv[1], (sys.argv[2:] or ["sweepteam"])[0]  # e.g. tcp/127.0.0.1:7447
config = zenoh.Config.from_json5(
    f'{{mode: "client", connect: {{endpoints: ["{router}"]}}, '
    "scouting: {multicast: {enabled: false}}}"
)


def show(sample):  # on a Zenoh thread: decode, print, return
    try:
        m = msgpack.unpackb(sample.payload.to_bytes())
        print(f"tick {m['tick']} robot {m['robot']} cell {m['cell']} {m['mode']}", flush=True)
    except Exception:  # not a pose we can read: skip it, as the team's own processes do
        pass


with zenoh.open(config) as session, session.declare_subscriber(f"{ns}/v1/robot/*/pose", show):
    while True:
        time.sleep(1)
