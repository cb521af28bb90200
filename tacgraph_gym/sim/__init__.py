"""The simulated world: PyBullet, objects, environment, fixture, grasp, pokes, insertion."""
