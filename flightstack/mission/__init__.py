"""What to fly: reference trajectories with their full state by differential flatness (circle,
figure-eight, minimum snap, agile dash, hover, descents), missions built from them (take off,
segments, land) and the faults a flight can have injected.

May import `model`.
"""
