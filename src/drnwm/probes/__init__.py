"""Probes of what a trained model uses: `drnwm probe anchor` (does an AC-DiT read its future anchor,
and could epipolar masks change what it predicts?) and `drnwm probe conditioning` (does a CDiT use
its context and its actions?)."""
