"""Pure computation: no UI, no devices, no threads of its own, no clock reads."""
