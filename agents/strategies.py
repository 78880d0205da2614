"""The coverage strategies a team can run (`--strategy`), kept apart from the brain so that the
command line can list them without loading the planner.

- paper: the algorithm as published, with DESIGN.md's decisions;
- greedy: the baseline every reviewer asks for: nearest uncovered cell, no boustrophedon order,
  no corner detection;
- improved: ours: Warnsdorff sweep steps on the known model (an unsensed neighbour counts half a
  way on; a small enclosed side of a split is swept first; a step that would cut an enclosed part
  off is not taken while another is not), goals to the closest bidder, goals
  left to a sweeping robot that is nearer to them, and the uncovered regions shared out among the
  robots that serve them (agents/core/regions.py).
"""

STRATEGIES = ("paper", "greedy", "improved")
