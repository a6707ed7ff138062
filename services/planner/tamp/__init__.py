"""Task and motion planning: the PDDL-style domain and breadth-first skeleton enumeration
(domain), and the sampling streams for the continuous parameters: antipodal grasps on a
collision mesh (grasps) and placements on support surfaces and in containers (placements)."""
