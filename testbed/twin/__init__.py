"""The local digital twin: SUMO intersections, RSU perception, recorded human driving.

Importing this package does not start or need SUMO; ``testbed.twin.world`` does when used.
"""
