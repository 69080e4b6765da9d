# State of the mock controller, published on /inf3dp/mock_hardware/execution at 50 Hz of simulated time.
std_msgs/Header header          # stamp on the simulated clock
string state                    # "idle", "executing", "paused", "stopped" or "fault"
string trajectory_id            # trajectory being executed ("" if none)
uint32 chunks_received          # chunks of that trajectory accepted so far
uint32 chunks_done              # chunks fully executed
uint32 chunk_count              # chunks the trajectory has in total (0 if unknown)
builtin_interfaces/Time last_chunk_stamp       # header stamp of the most recently accepted chunk (acknowledgement)
builtin_interfaces/Time executing_chunk_stamp  # header stamp of the chunk executing now (or executed last)
builtin_interfaces/Time executing_since        # controller time of that chunk's first sample (its trajectory time starts there)
builtin_interfaces/Duration executing_chunk_end  # time_from_start of that chunk's last point (with its stamp: which message it is)
uint64 activations              # trajectories that have started executing since start-up (a jump > 1 between two
                                # states: one ran in between that no state reports)
float64 progress                # executed fraction of the received trajectory time [0, 1]
float64 sim_time                # simulated time since start-up (s)
float64 speed                   # simulated seconds per wall-clock second
uint32 underruns                # control cycles in which the queue ran dry while executing
uint64 joint_states_published   # /joint_states messages published since start-up (for loss checks)
float64 max_lag                 # worst lag of the control loop behind its (speed-scaled) wall-clock schedule (s)
uint32 refused_chunks           # trajectory chunks refused since start-up
string message                  # why the controller stopped / faulted, or "" when all is well
