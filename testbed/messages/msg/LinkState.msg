# The testbed's own message (package ldt_msgs, not Autoware's): one emulated link's state.
# Published by the links node on /ldt/links/<link>/state at every change of the link (and again to a
# new subscriber); the bus tap's recordings and view write it once per world frame.

# the run clock (seconds since the drive's start; 0 before it)
std_msgs/Header header

# the link's name (the scenario's: <cav>.wifi, <cav>.mmwave, <cav>.cellular, <rsu>.backhaul)
string link

# the link carries traffic: in range and not in an outage
bool up

# the link's CAV is inside the link's range (always true for a link that follows no CAV)
bool in_range

# an outage fault holds the link down (by time, or after a number of delivered bytes)
bool outage

# the distance of the link's CAV to its RSU in metres (NaN: not known)
float64 distance_m

# what made this state: start, range, outage on, outage off, outage on after <N> B ('' not known)
string cause

# when the links node made that change: its wall clock, ns since the epoch (the link_state table's
# t_ns; 0: not known, a state the tap derived from the plan)
int64 link_time_ns
