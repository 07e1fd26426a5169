"""Point-tracker backends behind one protocol (`protocol.Tracker`)."""
