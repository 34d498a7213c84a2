"""TriPilot-FF services: station, robot, ui, and the `tripilot` command line."""
