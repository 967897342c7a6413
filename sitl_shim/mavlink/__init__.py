"""The simulated vehicle served over MAVLink like a PX4 vehicle (``aftc sitl``).

An edge of the simulator: it imports ``sitl_shim``, the core and ``aftc_companion.io`` (codec,
links, command-line values); nothing imports it but the command line and the tests.
"""
