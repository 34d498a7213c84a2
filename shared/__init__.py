"""TriPilot-FF common code: messages, keys, transport, loop, config, robot description, dynamics, feedback."""
