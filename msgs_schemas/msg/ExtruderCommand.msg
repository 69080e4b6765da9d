# Extruder set-point currently commanded by the (mock) controller, published on /inf3dp/extruder/command.
std_msgs/Header header          # stamp on the simulated clock
bool extruding                  # extrusion on
float64 flow                    # volumetric flow set-point (m^3/s)
float64 feed_rate               # filament feed rate set-point (m/s)
