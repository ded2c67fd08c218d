<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS transports for LiDAR clouds of several MB between processes on one machine:
     the default shared-memory segment (512 kB) makes best-effort clouds over about 1 MB
     fall back to UDP fragments that are lost. hregnet_ros uses this profile unless
     FASTRTPS_DEFAULT_PROFILES_FILE is set; give the LiDAR driver the same file. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large</transport_id>
      <type>SHM</type>
      <segment_size>33554432</segment_size>
      <maxMessageSize>16777216</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp_local</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="hregnet_large_clouds" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large</transport_id>
        <transport_id>udp_local</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
