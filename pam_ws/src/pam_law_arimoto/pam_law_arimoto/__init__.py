"""Arimoto's P-type learning law with a forgetting factor, a plugin of group pam_ws.controllers."""
