"""The simulated slave: Pinocchio model of arm + instrument, MuJoCo scene, wrench sensing."""
