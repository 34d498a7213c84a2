"""Station service: pedal and leader arms, the command stream, and the feedback cues."""
