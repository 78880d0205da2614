"""The experiment's time bounds: fault windows, pause and outage lengths, how long to wait."""

from __future__ import annotations

FAULT_WINDOW = (0.2, 0.6)  # fraction of the baseline's clock time in which faults fall
GARBAGE_WINDOW = (0.2, 0.8)  # garbage-fuzz publishes over this part of it
PAUSE_SHORT_S = 1.0  # < the world's tick timeout (2 s) and the robot's fence bound (1.5 s)
PAUSE_LONG_S = 6.0  # > the world's presumed-dead bound (2 missed ticks x 2 s tick timeout)
PARTITION_S = 6.0  # blackhole this long, then heal
# partition-host: > the presumed-dead bound (4 s), < Zenoh's lease (10 s): the link holds
PARTITION_HOST_S = 6.0
PRESUMED_DEAD_S = 4.0  # 2 missed tick deadlines x the world's 2 s tick timeout
LAB_HOSTS = 3  # partition-host's emulated hosts
RESTART_DOWN_S = 1.0  # a killed robot stays dead this long before it is started again
PROCESS_START_S = 3.0  # a robot process starts in ~3 s on an idle machine (imports, warm-up)
HANG_BOUND_S = 30.0  # kill-all: the verdict must come this soon after the last kill
# duplicate-id: the second process must have exited by then (a loaded machine starts it slowly)
DUPLICATE_EXIT_S = 60.0
GARBAGE_PERIOD_S = 0.05
# crash-before-join: the verdict this soon after the later of the last move and the join timeout
JOIN_END_BOUND_S = 15.0
LOST_BOUND_S = 10.0  # crash-monitor-unsupervised: the run ends this soon after the kill
DEFAULT_ACTIVE_S = 3.0  # when no baseline could be measured
ATTACK_S = 3.0  # an adversary keeps at it this long (or until the verdict)
