# The extrusion plan of one JointTrajectory message of a streamed trajectory (or of a whole goal).
# Published on /inf3dp/extruder/trajectory right before the JointTrajectory with the same header stamp; it ends
# at the same last time_from_start (the trajectory node sends the same points; another sender may start it
# earlier). Point i's values apply from its time_from_start to the next point's.
std_msgs/Header header                      # stamp: same as the matching JointTrajectory header stamp
string trajectory_id                        # identifies one streamed trajectory (all its messages)
uint32 chunk_index                          # 0-based index of the message
uint32 chunk_count                          # number of messages of the whole trajectory
builtin_interfaces/Duration[] time_from_start  # as in the JointTrajectory
float64[] flow                              # volumetric flow at the nozzle (m^3/s), >= 0
float64[] feed_rate                         # filament feed rate (m/s), >= 0
bool[] extruding                            # extrusion on (false during travel moves)
float64[] progress                          # plan time reached at each point (s; a braking tail slows down along
                                            # the path, a message sent under speed scaling is warped at its
                                            # start); empty: the time_from_start
