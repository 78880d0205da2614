"""Fault-injection experiments on real teams: `sweepteam faults` (issue 4).

```
sweepteam faults --scenario kill-one --map office --robots 4 --seeds 3 --out out/faults
sweepteam faults --scenario all --out out/faults-all
sweepteam faults --scenario forge-tick --security both --out out/adv   # without and with mTLS
```

Every run is a whole team of OS processes (`deploy.launcher.Team`), and the faults are real:
signals, process restarts, a TCP proxy, message chaos and garbage on the team's keys. The parts:

- `scenarios`: the registry; each scenario states its fault and its pass criterion;
- `injectors`: the faults, at times drawn from the run's seed in the scenario's window;
- `adversaries`: raw Zenoh clients forging for the team (`deploy.attacks`), an insider with
  robot-2's certificate under `--security mtls`; `adversary_judges`: what the router denied
  and our processes did not believe, and their criteria;
- `observer`: the experiment's own Zenoh session, which records a timeline of what it sees;
- `judges`: each scenario's preconditions (was the fault tested?) and checks (did it pass?);
- `measure`: detection and recovery times and the row's other figures;
- `runner`: one team per (scenario, seed), the seed's baseline first;
- `report`: ``report.md`` and the summary; `command`: the command itself.

The exit code is 0 when every row passed, 1 otherwise, 2 on bad input.
"""

from deploy.faults.command import run_faults_command
from deploy.faults.injectors import garbage_payloads
from deploy.faults.model import FaultRun, FaultScenario, FaultsError, Row, Settings
from deploy.faults.report import format_report_md, summarise
from deploy.faults.runner import run_faults, run_one
from deploy.faults.scenarios import SCENARIOS, format_scenarios, select_scenarios
from deploy.faults.timing import FAULT_WINDOW

__all__ = [
    "FAULT_WINDOW",
    "SCENARIOS",
    "FaultRun",
    "FaultScenario",
    "FaultsError",
    "Row",
    "Settings",
    "format_report_md",
    "format_scenarios",
    "garbage_payloads",
    "run_faults",
    "run_faults_command",
    "run_one",
    "select_scenarios",
    "summarise",
]
