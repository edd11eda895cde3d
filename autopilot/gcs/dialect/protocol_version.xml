<?xml version="1.0"?>
<!--
  MAVLink message 300, PROTOCOL_VERSION, exactly as upstream mavlink defines it (fields, order, types and
  descriptions of message_definitions/v1.0/minimal.xml from 2019, mavlink/mavlink PR #1178; moved to
  common.xml in 2025, PR #2318). pymavlink 2.4.50 ships ArduPilot's copy of the definitions, which has no
  message 300, so this one-message dialect is generated here with pymavlink's own mavgen:
  python -m autopilot.gcs.dialect (make dialect) writes protocol_version.py next to this file.

  Upstream's <wip/> marker (minimal.xml) and its later deprecation note (common.xml) change nothing on the
  wire and are left out. CRC extra of this definition: 217, payload 22 bytes (the C library's
  MAVLINK_MSG_ID_PROTOCOL_VERSION_CRC and _LEN); tests/test_gcs_dialect.py checks both.
-->
<mavlink>
  <messages>
    <message id="300" name="PROTOCOL_VERSION">
      <description>Version and capability of protocol version. This message can be requested with MAV_CMD_REQUEST_MESSAGE and is used as part of the handshaking to establish which MAVLink version should be used on the network. Every node should respond to a request for PROTOCOL_VERSION to enable the handshaking. Library implementers should consider adding this into the default decoding state machine to allow the protocol core to respond directly.</description>
      <field type="uint16_t" name="version">Currently active MAVLink version number * 100: v1.0 is 100, v2.0 is 200, etc.</field>
      <field type="uint16_t" name="min_version">Minimum MAVLink version supported</field>
      <field type="uint16_t" name="max_version">Maximum MAVLink version supported (set to the same value as version by default)</field>
      <field type="uint8_t[8]" name="spec_version_hash">The first 8 bytes (not characters printed in hex!) of the git hash.</field>
      <field type="uint8_t[8]" name="library_version_hash">The first 8 bytes (not characters printed in hex!) of the git hash.</field>
    </message>
  </messages>
</mavlink>
