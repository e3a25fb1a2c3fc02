"""The HiL shim: the exported C as an ECU on a CAN bus, the simulator as the plant."""
