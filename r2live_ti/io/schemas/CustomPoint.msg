# One Livox point (layout of the public message).
uint32 offset_time   # ns after CustomMsg.timebase
float32 x            # m, LiDAR frame
float32 y            # m
float32 z            # m
uint8 reflectivity   # 0..255
uint8 tag            # return / noise flags
uint8 line           # laser line index
