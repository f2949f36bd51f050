"""pam_tools: tools for a running stack (pam_topic)."""
