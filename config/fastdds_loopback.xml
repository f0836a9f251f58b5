<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Keep every Fast DDS socket on 127.0.0.1 (see README, "DDS stays on loopback").
  Select with FASTRTPS_DEFAULT_PROFILES_FILE=<this file>; tools/dev.py and the tests do.
  UDPv4 is limited to the loopback interface, shared memory carries local data, the built-in
  transports are off, and discovery uses 127.0.0.1 unicast (initial peer and metatraffic
  locator). maxInitialPeersRange lets up to 32 participants per domain find each other.
  Initial announcements: 50 at 100 ms (Fast DDS's default: 5 at 100 ms, then one every 3 s).
  A participant learns of one created after its own burst only from that one's burst, and
  answers at its next periodic announcement, up to 3 s later: a graph whose processes come
  up over 1-3 s (bringup: its monitor, then three nodes, then the plant) waited about 2 s
  per stage for it (lockstep chaotic, 4 processes: first sample 4.9-7.3 s, with this 2.9-3.3
  s; docs/performance.md).  The periodic announcements are unchanged.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>t3mpc_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
      <maxInitialPeersRange>32</maxInitialPeersRange>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>t3mpc_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="t3mpc_loopback_only" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>t3mpc_udp_loopback</transport_id>
        <transport_id>t3mpc_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>50</count>
            <period>
              <sec>0</sec>
              <nanosec>100000000</nanosec>
            </period>
          </initialAnnouncements>
        </discovery_config>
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
