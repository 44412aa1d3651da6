<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile with a 16 MiB shared-memory segment, so that KITTI-sized clouds
     (~2 MB) cross processes over best-effort QoS. Set FASTRTPS_DEFAULT_PROFILES_FILE to
     this file in every process on the machine (tools/env.sh does). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_big</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="big_shm" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_big</transport_id>
        <transport_id>udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
