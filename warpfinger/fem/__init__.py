"""The discrete model: the device model, material, contact, substrate and their host references."""
