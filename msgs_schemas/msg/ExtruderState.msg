# Measured (simulated) extruder state, published on /inf3dp/extruder/state.
std_msgs/Header header          # stamp on the simulated clock
bool extruding                  # material is being extruded
float64 flow                    # volumetric flow (m^3/s)
float64 feed_rate               # filament feed rate (m/s)
float64 filament_fed            # filament fed since start-up (m)
float64 volume_extruded         # material volume extruded since start-up (m^3)
