# One Livox LiDAR frame: public layout shared by livox_ros_driver and livox_ros_driver2.
std_msgs/Header header   # stamp: time of the frame (normally equal to timebase)
uint64 timebase          # ns, time of the first point in the frame
uint32 point_num         # number of entries in points
uint8 lidar_id           # device index on the driver's LiDAR list
uint8[3] rsvd            # reserved
CustomPoint[] points     # the points
