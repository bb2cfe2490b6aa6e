"""Suspension kinematics: geometry, direct linkage solution, roll-axis frame, roll-centre map."""
