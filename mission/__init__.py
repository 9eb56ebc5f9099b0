"""Goals and missions: sources (ground station, .plan files, command line) and the executor state machine."""
