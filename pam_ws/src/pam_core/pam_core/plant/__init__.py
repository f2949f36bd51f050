"""The PAM joint: the model (1)-(6) and its simulator."""
