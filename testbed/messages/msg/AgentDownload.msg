# The testbed's own message (package ldt_msgs, not Autoware's): where a CAV's agent download stands.
# Published by the CAV on /ldt/<cav>/agent_download at each change of state.

uint8 STATE_SELECTING=0
uint8 STATE_DOWNLOADING=1
uint8 STATE_LOADED=2
uint8 STATE_FAILED=3

# when the state changed (the run clock: seconds since the drive's start)
std_msgs/Header header

# one of the STATE_* constants
uint8 state

# the agent bundle's name (empty before one is selected)
string agent

# bytes of the transfer image received so far, and the image's size (0 while not known)
uint64 bytes_done
uint64 bytes_total

# why the download failed (the downloads table's reason), empty otherwise
string detail
