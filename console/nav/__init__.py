"""Navigation, Qt-free: the airway model, the tip's kinematics and camera lens, the EM track, its
registration to the airway, the plan to a target and the guidance that follows it."""
