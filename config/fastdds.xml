<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant profile of the kecbf_ros executables when discovery reaches beyond
  this machine (ROS_AUTOMATIC_DISCOVERY_RANGE other than LOCALHOST: SUBNET, SYSTEM_DEFAULT).
  kecbf_ros's environment.py points FASTRTPS_DEFAULT_PROFILES_FILE here unless the user gave
  a profile; on LOCALHOST it points at fastdds_loopback.xml.

  A participant announces itself every 3 s by default, and with discovery on localhost
  (unicast peers, no multicast) a new process learns of the ones already running mostly
  from their next periodic announcement: measured here, a new publisher
  matched the existing subscribers after 0 to 2.7 s, about half the time over 1.5 s.
  Announcing every 200 ms brings that to at most about 0.2 s; the cost is one small
  datagram per peer port every 200 ms. Everything else stays Fast DDS's default.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="kecbf_ros" is_default_profile="true">
    <rtps>
      <builtin>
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
