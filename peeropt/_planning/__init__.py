"""Planning peering motions: visibility of the target through the occluders (`visibility`), the planner
(`plan`), and the comparison of motions on a scene (`compare`)."""
