"""EvoGym 2.0.0's physical constants, as set in its C++ simulator.

Units are EvoGym's internal ones: lengths in metres with 0.1 m per voxel side, unit point mass,
time in seconds. Each value names the C++ member it reproduces (``ObjectCreator.h``,
``PhysicsEngine.h``, ``PhysicsEngine.cpp``, ``Sim.cpp``).
"""

from __future__ import annotations

#: Side of a voxel (ObjectCreator::cell_size).
CELL_SIZE = 0.1
#: Mass of every point (ObjectCreator::mass).
POINT_MASS = 1.0

#: Spring constants of the four voxel sides and the two diagonals, by material.
RIGID_MAIN_K = 300000000.0 / 3.5
RIGID_DIAGONAL_K = RIGID_MAIN_K / 2.0
ACTUATOR_MAIN_K = 300000000.0 / 5
ACTUATOR_DIAGONAL_K = ACTUATOR_MAIN_K / 2.0
SOFT_MAIN_K = 300000000.0 / 6
SOFT_DIAGONAL_K = SOFT_MAIN_K / 4.0

#: PhysicsEngine members.
VISCOUS_DRAG = 0.1
GRAVITY = 110.0
COLLISION_K_GROUND = 2000000.0 * 7
COLLISION_K_OBJECT = 300000.0 * 7
COLLISION_VEL_DAMPING = 140.0
COLLISION_BASE_DIST = 0.005
DYNAMIC_FRICTION = 0.2
FRICTION = 150.0 * 8

#: PhysicsEngine::update_actuators: rest lengths move this fraction of the way to their goal.
ACTUATOR_CONVERGENCE = 0.006
#: PhysicsEngine::resolve_edge_constraints: allowed strain of any spring, and of a rigid voxel's sides.
STRAIN_LIMIT = 0.25
STRAIN_LIMIT_RIGID = 0.03
#: Fraction of the excess strain removed per substep, for all springs and for rigid sides.
STRAIN_RELAX = 0.8
STRAIN_RELAX_RIGID = 0.5
#: PhysicsEngine::get_intersecting treats edges with |cross product| below this as parallel.
PARALLEL_TOL = 0.0001
#: PhysicsEngine::dist_point_edge returns DEGENERATE_DIST for edges shorter than DEGENERATE_EDGE.
DEGENERATE_EDGE = 0.000001
DEGENERATE_DIST = 1000.0

#: Sim.cpp: substeps per env step, and the RK4 step.
SUBSTEPS = 30
DT = 0.0001

#: EvoGymBase.step clips every action to this range.
ACTION_LOW = 0.6
ACTION_HIGH = 1.6
