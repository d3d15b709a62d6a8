"""Safety: the geometric safe zone, the safety layers of the chain, and the watchdog."""
