<?xml version="1.0" encoding="UTF-8" ?>
<!--
  pam_ws: the Fast DDS participant profile of the 1 kHz loop. UDPv4 on 127.0.0.1 only, no
  shared-memory transport, discovery by unicast to the localhost peers.

  Why: Fast DDS 2.14's shared-memory transport opens a port to a new peer lazily, on the first
  send, and checks the port's health inside that send; against a listener that is idle the check
  sleeps healthy_check_timeout_ms / 3 (333 ms) while it holds the participant's send mutex, so
  every publisher of the process (the valve command included) waits 333 ms. rmw_fastrtps adds its
  own SHM transport under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and honours a profile's
  transports only under SUBNET, so pam_ros.isolation sets SUBNET with this file; the white list
  and the unicast-only metatraffic keep every packet on the loopback interface.

  Use by hand (a real ROS install):
    export ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
    export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix pam_ros)/share/pam_ros/fastdds_loopback_udp.xml
  A rig whose drivers run on another machine needs that machine's interface in the white list
  and its address among the initial peers.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>pam_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
        <!-- participants per host that unicast discovery reaches, as rmw_fastrtps sets for LOCALHOST -->
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <!-- 4 MiB of socket receive buffer (capped by net.core.rmem_max; Fast DDS keeps what the
             kernel grants): with the OS default (208 KiB) the burst of small discovery datagrams a
             joining participant gets overflowed it (Udp RcvbufErrors), and each loss cost a
             reliable writer's heartbeat period to repair -->
        <receiveBufferSize>4194304</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="pam_udp_loopback" is_default_profile="true">
      <rtps>
        <userTransports><transport_id>pam_udp_loopback</transport_id></userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <discovery_config>
            <!-- a participant that joins learns of the others at their next announcement: with
                 Fast DDS's 3 s a node took up to 2.6 s to hear a publisher (20 joins, restarts
                 after kill -9 among them; 3.2 s with rmw's LOCALHOST set-up), which let a restarted
                 ILC node abort its trial for a stale sensor; with 0.5 s at most 0.39 s -->
            <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
          </discovery_config>
          <!-- a unicast metatraffic locator: no multicast discovery -->
          <metatrafficUnicastLocatorList><locator/></metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </initialPeersList>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
