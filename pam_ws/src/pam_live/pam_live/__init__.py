"""pam_live: a live view of a running stack in Foxglove (Studio, app.foxglove.dev) or Lichtblick."""
