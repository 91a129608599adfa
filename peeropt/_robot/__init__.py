"""The robot: its config, kinematics and batched inverse kinematics with MJX (`model`), and its reachable camera
poses (`reach`). mujoco is imported only when these are used."""
