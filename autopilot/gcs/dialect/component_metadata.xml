<?xml version="1.0"?>
<!--
  MAVLink message 397, COMPONENT_METADATA, exactly as upstream mavlink defines it (fields, order, types, units and
  descriptions as in the generated upstream libraries: c_library_v2 and the C++11 library put it in the common
  dialect, common/mavlink_msg_component_metadata.h, marked work in progress; it supersedes COMPONENT_INFORMATION
  395). pymavlink 2.4.50 ships ArduPilot's copy of the definitions, which has no message 397, so this one-message
  dialect is generated here with pymavlink's own mavgen: python -m autopilot.gcs.dialect (make dialect) writes
  component_metadata.py next to this file.

  Upstream's <wip/> marker changes nothing on the wire and is left out. CRC extra of this definition: 182,
  payload 108 bytes (the C library's MAVLINK_MSG_ID_COMPONENT_METADATA_CRC and _LEN, mavlink_msg_component_metadata.h);
  tests/test_gcs_dialect.py checks both.
-->
<mavlink>
  <messages>
    <message id="397" name="COMPONENT_METADATA">
      <description>
        Component metadata message, which may be requested using MAV_CMD_REQUEST_MESSAGE.

        This contains the MAVLink FTP URI and CRC for the component's general metadata file.
        The file must be hosted on the component, and may be xz compressed.
        The file CRC can be used for file caching.

        The general metadata file can be read to get the locations of other metadata files (COMP_METADATA_TYPE) and translations, which may be hosted either on the vehicle or the internet.
        For more information see: https://mavlink.io/en/services/component_information.html.

        Note: Camera components should use CAMERA_INFORMATION instead, and autopilots may use both this message and AUTOPILOT_VERSION.
      </description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="uint32_t" name="file_crc">CRC32 of the general metadata file.</field>
      <field type="char[100]" name="uri">MAVLink FTP URI for the general metadata file (COMP_METADATA_TYPE_GENERAL), which may be compressed with xz. The file contains general component metadata, and may contain URI links for additional metadata (see COMP_METADATA_TYPE). The information is static from boot, and may be generated at compile time. The string needs to be zero terminated.</field>
    </message>
  </messages>
</mavlink>
