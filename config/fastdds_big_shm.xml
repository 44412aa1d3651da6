<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile with a 16 MiB shared-memory segment, so that KITTI-sized clouds
     (~2 MB) cross processes over best-effort QoS. Set FASTRTPS_DEFAULT_PROFILES_FILE to
     this file in every process on the machine (tools/env.sh does).
     Reliable writers send a heartbeat every 100 ms (Fast DDS default: 3 s), so that a cloud
     whose fragments were lost (a burst over UDP before shared memory is in use, a full queue)
     is repaired within a scan period rather than seconds later, when a depth-1 reader has
     already moved on; UDP socket buffers are 4 MiB (two KITTI scans) where the kernel allows. -->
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
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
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
  <data_writer profile_name="fast_heartbeat" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
