<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for wta_pruner pipelines on one machine (forecaster, pruner and
  planners in processes of the same host). A 64-agent ForecastArray with K = 64,
  T = 80 and covariances is 6.6 MB: through the default 512 KB shared-memory segment it
  crosses in fragments, about 40 ms a message, and at 20 Hz a sustained stream loses
  messages (wta_pruner bench, README "Performance"). Here: shared memory only, with a
  64 MB segment. The segment belongs to the sending process, so every process of the
  pipeline sets

    export FASTRTPS_DEFAULT_PROFILES_FILE=<prefix>/share/wta_pruner/config/fastdds_shm_large.xml

  before it starts. Nothing leaves the machine, discovery included: a participant on
  another host needs a UDP transport added to userTransports.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="wta_pruner_shm_large" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
