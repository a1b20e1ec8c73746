<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant profile of the kecbf_ros executables when discovery stays on this
  machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, the default they set). kecbf_ros's
  environment.py points FASTRTPS_DEFAULT_PROFILES_FILE here unless the user gave a profile.

  Why UDP on 127.0.0.1 and no shared memory: a writer that pushes a sample into the
  shared-memory port of a reader whose process died (SIGKILL, a crash) blocks in the port's
  interprocess mutex for about 1 s, once or twice, before Fast DDS gives the port up; the
  publish call of every topic of that participant waits with it. Measured here: a killed
  subscriber of the filter's commands froze the sim's states and the filter's commands for
  1.0-2.5 s in about 1 trial of 10. UDP sends to a dead port without waiting.

  With LOCALHOST, rmw_fastrtps adds a shared-memory transport of its own to whatever the
  profile says, so the executables let rcl read SYSTEM_DEFAULT while they initialise
  (environment.rcl_init_environment) and this profile confines discovery and data to
  loopback by itself, as LOCALHOST does: UDP bound to 127.0.0.1 only, no multicast
  (a unicast metatraffic locator), peers looked for on 127.0.0.1 (32 participants, as
  rmw_fastrtps's LOCALHOST). Processes on the default transports (shared memory + UDP)
  discover these and exchange data with them over UDP.

  A participant announces itself every 3 s by default, and with unicast-only discovery a new
  process learns of the ones already running mostly from their next announcement (0 to
  2.7 s measured); every 200 ms brings that to about 0.2 s for one small datagram per peer
  port every 200 ms.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>kecbf_loopback_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
      <maxInitialPeersRange>32</maxInitialPeersRange>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="kecbf_ros_loopback" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>kecbf_loopback_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </metatrafficUnicastLocatorList>
        <initialPeersList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </initialPeersList>
        <discovery_config>
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>200000000</nanosec>
          </leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
