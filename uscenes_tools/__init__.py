"""uscenes-tools: raw underwater RGB + 3D-sonar logs to BEV occupancy training targets.

Stages (one module each): ``rosio`` (read/write logs) -> ``align`` -> ``accumulate`` ->
``raycast`` -> ``store``; ``sim`` writes realistic raw logs with known truth.
"""

__version__ = "0.1.0"
