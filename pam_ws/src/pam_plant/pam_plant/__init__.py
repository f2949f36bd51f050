"""pam_plant: the PAM joint model (1)-(6), its integrator, and the plant-simulator node."""
