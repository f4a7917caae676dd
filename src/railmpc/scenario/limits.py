"""Plausible ranges of the physical inputs: a value outside is refused at load."""

# what a train's full traction or braking force per unit of its inertial mass can plausibly
# be at standstill [m/s^2]: every real train lies well inside; a force read in N that was in
# kN (1000 times too weak) or the reverse does not
PLAUSIBLE_ACCEL_MPS2 = (0.05, 5.0)
