"""Cell flags: the one definition used by the kernels, the boundaries, the free surface and
the output (the snapshot `flag` field stores the first five as they are).

GAS 0, FLUID 1, INTERFACE 2, SOLID 3 (a wall or obstacle), PARTICLE 4. During the
free-surface conversion pass (kernels.freesurface) a cell may also hold TO_FLUID, TO_GAS,
NEW_IF (gas -> interface), IF_FROM_FLUID (fluid -> interface) or REVERTED (a TO_GAS cell
with no interface neighbour to take its mass stays interface).

Plain integers, no imports: numba kernels read them as compile-time constants.
"""
GAS, FLUID, INTERFACE, SOLID, PARTICLE = 0, 1, 2, 3, 4
TO_FLUID, TO_GAS, NEW_IF, IF_FROM_FLUID, REVERTED = 5, 6, 7, 8, 9
