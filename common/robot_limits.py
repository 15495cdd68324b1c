"""The manufacturer's joint limits of the KUKA LBR iiwa 14 R820 (its parameter table), per joint A1..A7.

Plain numbers with no model behind them, so that both the configuration (default clamps) and the robot
model can use them without importing each other.
"""

from __future__ import annotations

import numpy as np

POSITION_LIMIT_RAD = np.radians([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0])
VELOCITY_LIMIT_RAD_S = np.radians([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])
TORQUE_LIMIT_NM = np.array([320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0])
