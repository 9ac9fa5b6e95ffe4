<?xml version="1.0" encoding="UTF-8"?>
<!-- Example "user" network for docs/bring_your_own_intersection.md: a signalised four-way
     junction "J" centred at (500, 300), arms of 120 m rotated 20 degrees counterclockwise
     from the axes, two lanes each way. Built from this folder with netconvert, options
     -n tls_two_lane.nod.xml -e tls_two_lane.edg.xml -o tls_two_lane.net.xml
     and no-turnarounds true, offset.disable-normalization true (see the docs page).
     The harness never uses J's lights: it derives an unsignalised copy of this net. -->
<nodes>
    <node id="J" x="500.00" y="300.00" type="traffic_light"/>
    <node id="S" x="541.04" y="187.24" type="dead_end"/>
    <node id="E" x="612.76" y="341.04" type="dead_end"/>
    <node id="N" x="458.96" y="412.76" type="dead_end"/>
    <node id="W" x="387.24" y="258.96" type="dead_end"/>
</nodes>
