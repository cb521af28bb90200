"""The simulated world: PyBullet, the objects, the known environment, the grasp, pokes, insertion."""
