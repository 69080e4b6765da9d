# Extruder commands aligned to one chunk of the streamed JointTrajectory.
# Published on /inf3dp/extruder/trajectory right before the JointTrajectory chunk with the same
# chunk_index; point i applies at the same time_from_start as point i of that chunk.
std_msgs/Header header                      # stamp: same as the matching JointTrajectory header stamp
string trajectory_id                        # identifies one streamed trajectory (all its chunks)
uint32 chunk_index                          # 0-based index of the chunk
uint32 chunk_count                          # number of chunks of the whole trajectory
builtin_interfaces/Duration[] time_from_start  # relative to the chunk start, as in the JointTrajectory
float64[] flow                              # volumetric flow at the nozzle (m^3/s), >= 0
float64[] feed_rate                         # filament feed rate (m/s), >= 0
bool[] extruding                            # extrusion on (false during travel moves)
