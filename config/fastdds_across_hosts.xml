<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS settings for ninode_ros nodes on separate hosts (README.md, "Across machines"; docs/across-machines.md).
  Used with ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET (rmw_fastrtps applies a profile's transports only then; measured)
  and ROS_STATIC_PEERS listing every host, set through FASTRTPS_DEFAULT_PROFILES_FILE.

  * One UDPv4 transport whose sends never block: when a host loses its link, a blocking send waits until the kernel
    gives up resolving the peer (about 1-2 s, measured), and the publishing node stalls with it: a realtime plant
    stopped stepping for the whole of a 1 s cut. With non_blocking_send a datagram the kernel cannot queue is dropped
    and the reliable protocol resends it once the link is back.
  * No multicast listening locator for discovery (an explicit unicast metatraffic locator): discovery goes through
    the static peers, so it works on networks that carry no multicast.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>ninode_udp_non_blocking</transport_id>
        <type>UDPv4</type>
        <non_blocking_send>true</non_blocking_send>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="ninode_across_hosts" is_default_profile="true">
      <rtps>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator/>
          </metatrafficUnicastLocatorList>
        </builtin>
        <userTransports>
          <transport_id>ninode_udp_non_blocking</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
