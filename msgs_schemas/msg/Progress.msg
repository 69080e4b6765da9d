# Progress of a long-running planner / trajectory request, published on ~/progress.
std_msgs/Header header          # stamp: when the event happened (node clock)
string plan_dir                 # plan directory the work belongs to (absolute path)
string request                  # service that started the work: train_fields, generate_waypoints, plan_motion, compute_trajectory
string stage                    # current library stage / sub-step name
string state                    # "running", "succeeded", "failed" or "cancelled"
uint32 done                     # items done in the current stage
uint32 total                    # items in the current stage (0 if unknown)
float64 fraction                # done / total in [0, 1] (0 when total is 0)
float64 elapsed                 # seconds since the request started
string info_json                # stage-specific figures as a JSON object (e.g. {"loss": 0.01})
string message                  # human-readable message (error text when state is "failed")
