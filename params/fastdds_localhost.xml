<?xml version="1.0" encoding="UTF-8" ?>
<!--
  tsc-ros: keep all DDS traffic on this host (Fast DDS 2.14, ROS 2 Jazzy).

  Applied by tsc_ros.rosenv through FASTRTPS_DEFAULT_PROFILES_FILE, together with
  RMW_IMPLEMENTATION=rmw_fastrtps_cpp, an isolated ROS_DOMAIN_ID and
  ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT. The range must not be LOCALHOST: with LOCALHOST,
  rmw_fastrtps_cpp (Jazzy) appends its own UDPv4 transport without an interface allowlist to the
  transports below, which binds send sockets on 0.0.0.0 and on every network interface. With
  SUBNET it adds the multicast group 239.255.0.1 to the initial peers. With SYSTEM_DEFAULT this
  profile alone decides.

  What the profile does:
  * The builtin transports (UDP on every interface, discovery multicast) are off; only the two
    transports declared below exist.
  * Shared memory carries data between processes of this host whenever it can.
  * UDPv4 is restricted to the loopback interface: every UDP socket, listening or sending, is
    bound to 127.0.0.1.
  * Discovery is unicast only: a participant listens for discovery on 127.0.0.1 (port from the
    RTPS well-known port formula for its domain and participant id), announces itself to the
    discovery ports of participant ids 0..maxInitialPeersRange-1 on 127.0.0.1, and has no
    multicast locator (an explicit unicast metatraffic locator suppresses the default multicast
    one).

  Limit: a participant announces itself only to the first maxInitialPeersRange participant ids
  of its domain, so at most that many ROS processes (one participant per rclpy context) can all
  discover each other on one domain. 32 leaves room for the sim node, a large corridor of
  controllers and a few echo tools.

  Users deploying across hosts supply their own profile.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>tsc_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>tsc_udp_loopback</transport_id>
        <type>UDPv4</type>
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="tsc_ros_localhost" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>tsc_shm</transport_id>
          <transport_id>tsc_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
