"""Time stepping and equilibrium: explicit dynamics, XPBD, Newton statics."""
