"""sitl_shim: a simulated quadrotor (plant, IMU, faults, LADRC firmware loop)."""
