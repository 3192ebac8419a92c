<?xml version="1.0" encoding="UTF-8" ?>
<!-- The Fast DDS profile of the stack's processes (vivla_ros/dds.py sets FASTRTPS_DEFAULT_PROFILES_FILE to this
     file unless the caller set one). It changes one thing: a reliable writer with unacknowledged samples sends
     its heartbeat every 100 ms instead of every 3 s, so a lost sample is resent within about 0.1 s. Lost samples
     of the ingest's latched messages reached the policy and the recorder 2.9-3.0 s late in 8 of 35 demo runs
     (docs/latency.md). Everything else keeps the Fast DDS defaults, and the ROS QoS of each topic still applies. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <publisher profile_name="vivla_default_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </publisher>
</profiles>
