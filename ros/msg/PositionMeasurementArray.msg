std_msgs/Header header
people_msgs/PositionMeasurement[] people
float32[] cooccurrence
