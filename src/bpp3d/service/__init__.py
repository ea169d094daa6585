"""The planning service of a palletizing cell (section 4.1): server, journal, client and the
simulated detection and robot terminals."""
