"""What is read off a simulated finger: probes, sensors, measured data, readouts, beam theory."""
