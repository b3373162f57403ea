"""Everything that runs on the robot computer: runtime, perception, navigation, control, daemons."""
