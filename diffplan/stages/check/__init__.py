"""Stage `check`: controllability (Lie brackets or Kalman rank) and the non-characteristic boundary."""
