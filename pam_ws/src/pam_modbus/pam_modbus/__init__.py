"""Modbus TCP for pam_ws: the device backend (pam_modbus.backend), its register map
(pam_modbus.register_map) and the simulated joint behind it (pam_modbus.sim_server)."""
