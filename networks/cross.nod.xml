<?xml version="1.0" encoding="UTF-8"?>
<!-- Four-way intersection "C" at the origin, 100 m arms. Junction type right_before_left:
     with pass="true" on every connection (cross.con.xml) nobody yields in SUMO, yet SUMO
     still checks junction collisions (an "unregulated" junction would not). -->
<nodes>
    <node id="C" x="0.0" y="0.0" type="right_before_left" radius="8.0"/>
    <node id="S" x="0.0" y="-100.0" type="dead_end"/>
    <node id="E" x="100.0" y="0.0" type="dead_end"/>
    <node id="N" x="0.0" y="100.0" type="dead_end"/>
    <node id="W" x="-100.0" y="0.0" type="dead_end"/>
</nodes>
