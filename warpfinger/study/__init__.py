"""Studies over runs: the sensor sweep, the paper's study and its report."""
