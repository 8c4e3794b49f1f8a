# The testbed's own message (package ldt_msgs, not Autoware's): one emulated link's state.
# Written by the bus tap (MCAP recordings, live view) on /ldt/links/<link>/state.

# the run clock (seconds since the drive's start)
std_msgs/Header header

# the link's name (the scenario's)
string link

# false while the link is in an outage
bool up

# the distance of the link's CAV to its RSU in metres (NaN: not known)
float64 distance_m
